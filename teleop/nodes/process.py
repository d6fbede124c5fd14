"""Running a control-loop node (master, slave) as an OS process.

The common lifecycle: ``with open_session(conf) as session`` (``zenoh.open`` whose close is bounded), real-time
scheduling with the loop thread on top and Zenoh's threads below it, SIGINT/SIGTERM stop the loop cleanly,
the device is connected for the loop's lifetime (torques zeroed and drives
disabled on the way out, whatever happens), the node's declarations are
undone and its statistics written.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Callable

import zenoh

from device.backends.base import Device
from device.settings import Settings, setting
from teleop.nodes.stop_signals import StopOnSignals
from teleop.transport.session import LinkAudit, ZenohOptions, open_session
from teleop.transport.timing import (
    CpuMeter,
    check_cpus,
    normal_thread,
    pin_process,
    prepare_realtime_process,
    realtime_thread,
    service_threads_priority,
)


@dataclass(frozen=True)
class LoopOptions(Settings):
    """The options every control-loop process (master, slave) takes: which device, how fast, how long."""

    device: str = setting("sim", "device backend: sim; can (real drives: give --device-config); can-emulated "
                          "(slave only: the CAN backend on emulated drives); touch (a 3D Systems Touch / Phantom "
                          "Omni over OpenHaptics: docs/hardware.md)", metavar="NAME")
    device_config: str | None = setting(None, "backend configuration file (CAN: docs/can.md; touch: "
                                        "docs/hardware.md)", metavar="FILE")
    device_name: str | None = setting(None, "touch: the device's configuration name (Touch_Setup; "
                                      "`palpate devices` lists them); default: the first configured device",
                                      metavar="NAME")
    hd_library: str | None = setting(None, "touch: the libHD.so to load (default: the system's); 'standin' "
                                     "builds palpate's stand-in, moved by the simulator", metavar="PATH")
    seed: int = setting(0, "seed of the simulation's tissue and noise")
    rate: float = setting(1000.0, "control rate", unit="Hz", bounds=(100.0, 5000.0))
    duration: float | None = setting(None, "stop after this many seconds", unit="s", bounds=(0.0, None), open_low=True)
    stats: str | None = setting(None, "write the process's statistics (JSON) here on exit", metavar="FILE")
    realtime: bool = setting(True, "ask for SCHED_FIFO priority for the control loop")
    cpus: tuple[int, ...] | None = setting(None, "pin the process (its loop, Zenoh's and every other thread) to "
                                           "these CPUs, e.g. --cpus 1 (docs/teleoperation.md, \"Scheduling\"); "
                                           "default: wherever the kernel puts it", bounds=(0, None), metavar="CPU")
    log_level: str = setting("INFO", "logging level: DEBUG, INFO, WARNING or ERROR")

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.cpus is not None:
            check_cpus(self.cpus)   # refused before any device or session exists (pinned in serve)
        if (self.device_name or self.hd_library) and self.device != "touch":
            from device.errors import ConfigError

            raise ConfigError(f"--device-name and --hd-library are options of --device touch, not of "
                              f"--device {self.device}")

    @property
    def dt(self) -> float:
        """The control period, s."""
        return 1.0 / self.rate


def open_loop_device(loop: LoopOptions, dt: float, physics=None) -> Device:
    """The device ``loop`` names, for the backends that read their own configuration (not sim).

    ``touch`` takes its file (``--device-config``), then ``--device-name``
    and ``--hd-library`` over it, and the loop's period; ``physics`` is the
    stand-in's simulated arm (:class:`device.backends.touch.standin.StandinPhysics`).
    """
    from device.backends.registry import open_device

    if loop.device == "touch":
        from device.backends.touch import TouchConfig, TouchOmni

        cfg = TouchConfig.coerce(loop.device_config).with_overrides(name=loop.device_name, library=loop.hd_library,
                                                                    period=dt)
        return TouchOmni(cfg, physics=physics)
    return open_device(loop.device, loop.device_config) if loop.device_config else open_device(loop.device)


def uses_standin(loop: LoopOptions) -> bool:
    """True when the device is a Touch on palpate's stand-in library (which needs a simulated arm)."""
    if loop.device != "touch":
        return False
    library = loop.hd_library
    if library is None and loop.device_config:
        from device.backends.touch import TouchConfig

        library = TouchConfig.coerce(loop.device_config).library
    if library == "standin":
        return True
    if library is None:
        return False
    from device.backends.touch import hd

    return hd.load_library(library).standin


def warm_up_compiled_core() -> float:
    """Compile (first run after an install, cold cache) or load (cached) the numba kernels the control
    processes use: the simulated Omni's integrator, the FTO/ESO on both models and the tracking law.  Returns the seconds it took.

    Each control process warms its own kernels before its first deadline
    anyway; a launcher calls this first so that the processes it starts
    load the cache instead of compiling the same kernels side by side.
    """
    import time

    from device.backends.sim import SimulatedOmni
    from device.models.by_name import make_model
    from estimation.observers.interface import make_observer

    t0 = time.monotonic()
    import teleop.control.law_kernels  # noqa: F401  (compiled at import: the tracking law)

    SimulatedOmni()
    for name in ("rigid", "paper"):
        make_observer("fto", make_model(name), 1e-3)
    return time.monotonic() - t0


def serve(options: ZenohOptions, make_node: Callable[[zenoh.Session], object], device: Device,
          duration: float | None = None, stats_path: str | None = None, realtime: bool = True,
          cpus: tuple[int, ...] | None = None):
    """Run ``make_node(session)``'s loop until a signal or ``duration``; returns the node.

    The node provides ``declare()``, ``warm_up()``, ``run(duration)``,
    ``stop()``, ``undeclare()``, ``report()`` and a ``stats`` dict.  ``cpus``: pin the
    whole process to these CPUs first (:func:`~teleop.transport.timing.pin_process`).
    """
    prepare_realtime_process()
    pinned = pin_process(cpus) if cpus is not None else None   # before Zenoh's threads exist: they inherit it
    with open_session(options.config()) as session:
        # every peer that links to this process, with its certificate's role (logged; in the statistics)
        links = LinkAudit(session, secure=options.keys is not None,
                          own_role=options.roles[0] if len(options.roles) == 1 else None)
        node = make_node(session)
        with StopOnSignals(node.stop):   # never Python code in a signal handler (teleop.nodes.stop_signals)
            node.declare()
            node.stats["cpus"] = list(pinned) if pinned is not None else None
            meter = CpuMeter()
            try:
                with device:
                    # warmed at normal priority: its tens of ms (first calls, a garbage collection) under SCHED_FIFO
                    # held another loop on the same CPU 50 ms late at every start
                    node.warm_up()
                    # then the loop thread at the top real-time priority; Zenoh's and the device's threads below
                    # it, above ordinary programs (teleop.transport.timing: realtime_thread, service_threads_priority)
                    node.stats["scheduling"] = realtime_thread() if realtime else "default"
                    node.stats["service_threads"] = service_threads_priority() if realtime else "default"
                    node.run(duration)
            finally:
                # the device is safe (torques zeroed, drives disabled): the rest (statistics, undeclaring, closing
                # the session: tens of ms) at normal priority, not ahead of another loop on the same CPU
                if realtime:
                    normal_thread()
                node.stats["cpu"] = meter.summary()
                node.stats["links"] = links.summary()
                links.close()
                node.undeclare()
                if stats_path:
                    with open(stats_path, "w") as fh:
                        json.dump(node.report(), fh, indent=2)
    return node
