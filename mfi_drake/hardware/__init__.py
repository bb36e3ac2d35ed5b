"""A path to a real Panda: the controller diagram over Drake's LCM Panda messages.

- :mod:`.config`: ``HardwareConfig``; :mod:`.interface`: ``MakeHardwareInterface`` (the
  station's ports from ``lcmt_panda_status`` / ``lcmt_force_torque``, torque commands out);
- :mod:`.driver`: ``MakeSimulatedDriver`` (the station as a Panda driver on LCM);
- :mod:`.run`: real-time and lock-step runners; :mod:`.tcpq_hub`: a loopback LCM TCP hub;
- :mod:`.cli`: ``mfi-drake sim-driver`` and ``mfi-drake run --hardware lcm``.
"""

__all__ = ["HardwareConfig", "MakeHardwareInterface"]


def __getattr__(name):
    """Lazy exports: ``python -m mfi_drake.hardware.tcpq_hub`` must not import pydrake."""
    if name == "HardwareConfig":
        from mfi_drake.hardware.config import HardwareConfig
        return HardwareConfig
    if name == "MakeHardwareInterface":
        from mfi_drake.hardware.interface import MakeHardwareInterface
        return MakeHardwareInterface
    raise AttributeError(name)
