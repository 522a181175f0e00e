"""Backends chosen by name and imported lazily (python-can's `BACKENDS` style).

`import hal` pulls in neither `can` nor `cv2`; a backend's module is imported only when
it is chosen, and a missing optional dependency is reported with what to install.
"""
from __future__ import annotations

import importlib

from hal.interfaces import BackendUnavailable

#: role -> name -> (module, class name)
BACKENDS: dict[str, dict[str, tuple[str, str]]] = {
    "motor": {
        "can": ("hal.can_motor", "CanMotorDriver"),
        "sim": ("sim_hal.sim_can_motor", "SimulatedCanMotor"),
        "direct": ("sim_hal.direct_drive", "DirectDrive"),
    },
    "ball": {
        "camera": ("vision.capture", "CameraBallSensor"),
        "sim_camera": ("sim_hal.camera", "SimCameraSensor"),
        "ideal": ("sim_hal.ball_sensors", "PlantBallSensor"),
        "udp": ("sim_hal.ball_sensors", "UdpBallSensor"),
    },
}


def register(role: str, name: str, module: str, cls: str) -> None:
    """Add a backend (for plug-ins and tests)."""
    BACKENDS.setdefault(role, {})[name] = (module, cls)


def load_backend(role: str, name: str):
    """Return the backend class for `role`/`name`, importing its module now.

    Raises ValueError for an unknown name (listing the known ones) and BackendUnavailable
    (an ImportError) naming the missing package when its dependency is absent.
    """
    table = BACKENDS.get(role)
    if table is None:
        raise ValueError(f"unknown HAL role {role!r}; known: {sorted(BACKENDS)}")
    if name not in table:
        raise ValueError(f"unknown {role} backend {name!r}; known: {sorted(table)}")
    module, cls = table[name]
    try:
        mod = importlib.import_module(module)
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise BackendUnavailable(
            f"{role} backend {name!r} needs {exc.name!r}: pip install {exc.name}") from exc
    return getattr(mod, cls)
