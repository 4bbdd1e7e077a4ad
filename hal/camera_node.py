"""``vservo camera``: a real camera (OpenCV ``VideoCapture``) or a folder of images -> image messages.

Publishes :class:`hal.messages.ImageMsg` on ``vservo/<robot>/camera/image`` at ``--rate``
(or as fast as the device delivers with ``--rate 0``), raw on one host or compressed
(``--encoding jpeg|png``) across machines. ``SOURCE`` is a camera index (``0``), a device
(``/dev/video0``), a video file or URL, an image file or a folder of images
(:func:`vision.sources.open_source`); ``--loop`` replays a folder forever. A frame that
cannot be read is counted in the health message's last error, and the program goes on.
"""

from __future__ import annotations

import argparse
import logging
import time

from hal.errors import VservoError
from hal.messages import ImageMsg
from hal.runtime.cli_args import rate_or_zero_hz
from hal.runtime.health import now_stamp
from hal.runtime.node import LoopClock
from hal.runtime.program import ProgramStart, add_program_arguments, run_program

log = logging.getLogger("vservo.camera")
PROGRAM = "camera"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("source", help="camera index, device, video file / URL, image file or folder")
    parser.add_argument("--rate", type=rate_or_zero_hz, default=30.0, help="frames per second to publish [Hz] (0: as fast as the source gives them; default 30)")
    parser.add_argument("--encoding", choices=("raw", "jpeg", "png"), default="raw", help="raw on one host; jpeg or png across machines (default raw)")
    parser.add_argument("--jpeg-quality", type=_quality, default=90, help="JPEG quality 1..100 (default 90)")
    parser.add_argument("--loop", action="store_true", help="folder/file: start again after the last image")
    parser.add_argument("--width", type=_pixels, default=None, help="capture width to request from a device [px]")
    parser.add_argument("--height", type=_pixels, default=None, help="capture height to request from a device [px]")
    add_program_arguments(parser)


def _int_in(text: str, lo: int, hi: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if not lo <= value <= hi:
        raise argparse.ArgumentTypeError(f"{text!r} is not in {lo}..{hi}")
    return value


def _quality(text: str) -> int:
    return _int_in(text, 1, 100)


def _pixels(text: str) -> int:
    return _int_in(text, 1, 16384)


def run(args: argparse.Namespace) -> int:
    return run_program(PROGRAM, args, log, _run)


def _run(start: ProgramStart) -> int:
    from vision.exceptions import SourceError, SourceExhausted
    from vision.sources import FileSource, open_source

    args, keys = start.args, start.keys
    try:
        source = open_source(args.source)
        if isinstance(source, FileSource):
            source.loop = args.loop
        elif args.width or args.height:
            source.close()
            source = open_source(args.source, width=args.width, height=args.height)
    except SourceError as exc:
        from hal.runtime.cli_args import ProgramError

        raise ProgramError(f"cannot open the image source: {exc}") from None
    seq = 0
    with source, start.runtime(target_rate_hz=args.rate, recoverable=(VservoError,)) as node:
        node.state = "running"
        clock = LoopClock(args.rate, PROGRAM) if args.rate > 0 else None
        node.clock = clock or LoopClock(30.0, PROGRAM)
        while not node.stop.is_set():
            try:
                _stamp, image = source.read()
            except SourceExhausted:
                log.info("source exhausted after %d frame(s)", seq)
                break
            except SourceError as exc:
                node.record_error(exc)
                time.sleep(0.1)
                continue
            seq += 1
            try:
                msg = ImageMsg.from_array(seq, now_stamp(), image, args.encoding, args.jpeg_quality)
            except ValueError as exc:
                node.record_error(exc)
                continue
            node.publish(keys.image, msg)
            node.publish_health()
            if clock is not None:
                clock.sleep()
            else:
                node.clock.tick()
    return 0

