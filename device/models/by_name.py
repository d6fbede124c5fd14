"""Choosing a dynamic model by name, optionally with calibrated parameters."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from device.errors import ConfigError, ModelError
from device.models.interface import RobotModel

MODEL_NAMES = ("rigid", "paper")


def sim_params_file() -> Path:
    """π of the paper's model calibrated on the simulated Omni (``palpate calibrate
    --model paper --duration 60 --seed 0``), shipped in device/data."""
    from importlib import resources

    return Path(str(resources.files("device") / "data" / "paper_pi_sim.json"))


def make_model(
    name: str = "rigid",
    *,
    params_file: str | Path | None = None,
    urdf: str | Path | None = None,
    for_simulator: bool = False,
) -> RobotModel:
    """Build the ``rigid`` (Pinocchio, URDF) or ``paper`` (Appendix A) model.

    Parameters
    ----------
    name : {"rigid", "paper"}
    params_file : path, optional
        A π file written by ``palpate calibrate`` for this model; its
        parameter names must match the model's, in order.
    urdf : path, optional
        URDF for the rigid model (default: the shipped one).
    for_simulator : bool
        For the paper model without ``params_file``: use π calibrated on the
        simulated Omni instead of the paper's Table A1 (which describes the
        authors' physical device, not the simulated plant).
    """
    if name == "rigid":
        from device.models.rigid import RigidOmniModel

        model: RobotModel = RigidOmniModel(urdf)
    elif name == "paper":
        from device.models.paper import PaperOmniModel

        model = PaperOmniModel()
        if params_file is None and for_simulator:
            params_file = sim_params_file()
    else:
        raise ConfigError(f"unknown robot model {name!r}; choose one of {', '.join(MODEL_NAMES)}")
    if params_file is not None:
        model = apply_params_file(model, params_file)
    return model


def apply_params_file(model: RobotModel, path: str | Path) -> RobotModel:
    """``model`` with the parameters of a calibration file (validated against its names)."""
    from device.models.paper import load_params_file

    doc = load_params_file(path)
    if doc["model"] != model.name:
        raise ModelError(f"parameter file {path} is for the {doc['model']!r} model, not {model.name!r}")
    names = list(doc["params"].keys())
    expected = list(model.param_names)
    if names != expected:
        missing = [n for n in expected if n not in names]
        extra = [n for n in names if n not in expected]
        raise ModelError(
            f"parameter file {path} does not match the {model.name} model's parameters "
            f"(missing: {missing[:3]}{'...' if len(missing) > 3 else ''}; unexpected: {extra[:3]}"
            f"{'...' if len(extra) > 3 else ''}); was it written for another URDF?"
        )
    return model.with_params(np.array([doc["params"][n] for n in names], dtype=float))
