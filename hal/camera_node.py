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
from hal.runtime.config import add_zenoh_arguments, config_from_args
from hal.runtime.health import now_stamp
from hal.runtime.keys import Keys
from hal.runtime.node import LoopClock, NodeRuntime, setup_logging

log = logging.getLogger("vservo.camera")
PROGRAM = "camera"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("source", help="camera index, device, video file / URL, image file or folder")
    parser.add_argument("--rate", type=float, default=30.0, help="frames per second to publish [Hz] (0: as fast as the source gives them; default 30)")
    parser.add_argument("--encoding", choices=("raw", "jpeg", "png"), default="raw", help="raw on one host; jpeg or png across machines (default raw)")
    parser.add_argument("--jpeg-quality", type=int, default=90)
    parser.add_argument("--loop", action="store_true", help="folder/file: start again after the last image")
    parser.add_argument("--width", type=int, default=None, help="capture width to request from a device")
    parser.add_argument("--height", type=int, default=None, help="capture height to request from a device")
    parser.add_argument("--verbose", "-v", action="store_true")
    add_zenoh_arguments(parser)


def run(args: argparse.Namespace) -> int:
    from vision.exceptions import SourceError, SourceExhausted
    from vision.sources import FileSource, open_source

    setup_logging(args.verbose)
    keys = Keys(args.robot)
    try:
        source = open_source(args.source)
        if isinstance(source, FileSource):
            source.loop = args.loop
        elif args.width or args.height:
            source.close()
            source = open_source(args.source, width=args.width, height=args.height)
    except SourceError as exc:
        log.error("cannot open the image source: %s", exc)
        return 1
    seq = 0
    with source, NodeRuntime(PROGRAM, keys, config_from_args(args, PROGRAM), target_rate_hz=args.rate, recoverable=(VservoError,)) as node:
        node.stop.install()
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
