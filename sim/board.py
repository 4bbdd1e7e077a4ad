"""A calibration board in a MuJoCo scene: a texture of the board, rendered with the scene (EGL).

:func:`add_board` adds to a scene's ``mujoco.MjSpec`` a thin plane geom ``calibration_board``
textured with :meth:`vision.calibration.CalibrationBoard.render` (white margin of half a square
all round), lying on the target plate's face (body ``target``), centred on the target frame and
with the board frame's axes along the target frame's (x along the long side, z into the plate),
1 mm in front of the plate. The board's pose in the world is then
:func:`world_from_board` (tests/test_calibration_sim.py checks it against PnP on rendered views).
"""

from __future__ import annotations

import numpy as np

from vision.calibration import CalibrationBoard

BOARD_GEOM = "calibration_board"
BOARD_BODY = "target"
#: the board lies this far in front of the plate face, towards the camera [m]
BOARD_STANDOFF = 0.001
#: white margin round the squares, in squares
BOARD_MARGIN_SQUARES = 0.5
#: texture resolution [texels a square]
TEXELS_PER_SQUARE = 160


def add_board(spec, board: CalibrationBoard, body: str = BOARD_BODY) -> None:
    """Add ``board`` to ``spec`` (a mujoco.MjSpec) on ``body``'s face (see the module docstring)."""
    import mujoco

    image = board.render(TEXELS_PER_SQUARE, BOARD_MARGIN_SQUARES)
    height, width = image.shape
    tex = spec.add_texture(name=f"{BOARD_GEOM}_texture", type=mujoco.mjtTexture.mjTEXTURE_2D, width=width, height=height, nchannel=3)
    tex.data = np.repeat(image[:, :, None], 3, axis=2).tobytes()
    material = spec.add_material(name=f"{BOARD_GEOM}_material", specular=0.0, shininess=0.0)
    material.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = tex.name
    w, h = board.size
    margin = BOARD_MARGIN_SQUARES * board.square_length
    # a plane's normal is its +z: turned 180 deg about x to face the camera (the target's z points into the plate)
    spec.body(body).add_geom(
        name=BOARD_GEOM, type=mujoco.mjtGeom.mjGEOM_PLANE, size=[w / 2 + margin, h / 2 + margin, 0.01],
        pos=[0.0, 0.0, -BOARD_STANDOFF], quat=[0.0, 1.0, 0.0, 0.0], material=material.name, contype=0, conaffinity=0,
    )  # fmt: skip


def world_from_board(world, board: CalibrationBoard) -> tuple[np.ndarray, np.ndarray]:
    """The board frame's pose in the world (R (3, 3), p (3,) [m]) in ``world`` (a SimWorld with the board)."""
    with world.lock:
        world.sync_kinematics()
        body = world.model.body(BOARD_BODY).id
        R = world.data.xmat[body].reshape(3, 3).copy()
        p = world.data.xpos[body].copy()
    origin = -board.centre + np.array([0.0, 0.0, -BOARD_STANDOFF])  # board origin in the target frame
    return R, p + R @ origin
