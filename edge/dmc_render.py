"""One reusable 64x64 camera per environment, in the paper's faithful mode or a fast mode.

`faithful` renders exactly what `physics.render(H, W, camera_id=cam)` renders (tests check pixel
equality), but keeps one dm-control Camera instead of building a scene per call. `fast` turns off
shadows and reflections: the 2048 shadow map dominates a 64x64 frame's cost on a software renderer
(benchmarks/render_fast.py measures the speed and the pixel difference per task). The adaptive
masking rule's "low" judge (frame_judge.py) is one more FrameRenderer per env, 16 x 16 in `fast`
mode (benchmarks/mask_cost.py measures what it costs).
"""
from __future__ import annotations

import numpy as np

MODES = ("faithful", "fast")
FAST_FLAGS = {"shadow": False, "reflection": False}


class FrameRenderer:
    def __init__(self, physics, size: int, camera: int, mode: str = "faithful"):
        if mode not in MODES:
            raise ValueError(f"env.render: expected one of {MODES}, got {mode!r}")
        from dm_control.mujoco.engine import Camera
        ncam = physics.model.ncam
        if not 0 <= camera < ncam:
            raise ValueError(f"env.camera: camera {camera} does not exist (the model has {ncam})")
        self.mode = mode
        self.calls = 0
        self._flags = dict(FAST_FLAGS) if mode == "fast" else None
        self._camera = Camera(physics, height=size, width=size, camera_id=camera)

    def render(self) -> np.ndarray:
        """The current frame as a fresh (H, W, 3) uint8 array (the camera reuses its buffer)."""
        self.calls += 1
        frame = self._camera.render(render_flag_overrides=self._flags)
        return np.ascontiguousarray(frame, dtype=np.uint8).copy()

    def close(self) -> None:
        if self._camera is not None:
            self._camera._scene.free()  # dm-control's own physics.render frees its scene the same way
            self._camera = None
