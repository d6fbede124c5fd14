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


#: named parameter sets of the paper's model (``--params``); anything else is a calibration file
PARAM_SETS = ("table-a1", "sim")
PARAMS_HELP = ("parameter set of the dynamic model: table-a1 (the paper's Table A1, the authors' physical Omni; "
               "paper model only), sim (calibrated on the simulated Omni; paper model only) or a FILE written by "
               "'palpate calibrate' (either model). Default: the URDF's inertias for the rigid model; for the paper "
               "model sim (simulation, offline re-runs), table-a1 for a slave on a real device")


def make_model(
    name: str = "rigid",
    *,
    params: str | Path | None = None,
    params_file: str | Path | None = None,
    urdf: str | Path | None = None,
    for_simulator: bool = False,
) -> RobotModel:
    """Build the ``rigid`` (Pinocchio, URDF) or ``paper`` (Appendix A) model with a named parameter set.

    Parameters
    ----------
    name : {"rigid", "paper"}
    params : {"table-a1", "sim"} or path, optional
        The parameter set π: ``"table-a1"`` (the paper's Table A1, identified
        on the authors' physical Omni), ``"sim"`` (calibrated on the simulated
        Omni, shipped), or a π file written by ``palpate calibrate`` for this
        model (its parameter names must match the model's, in order).  The
        named sets exist for the paper model only.  Default: the rigid
        model's URDF inertias; for the paper model ``"sim"`` when
        ``for_simulator`` and ``"table-a1"`` otherwise.
    params_file : path, optional
        Same as a file given as ``params`` (kept for callers that only pass files).
    urdf : path, optional
        URDF for the rigid model (default: the shipped one).
    for_simulator : bool
        The model will drive or observe the simulated Omni (chooses the
        paper model's default parameter set, see ``params``).

    Returns
    -------
    RobotModel
        With ``param_set`` naming the parameters it carries (``"urdf"``,
        ``"table-a1"``, ``"sim"`` or the file's path), for log lines and
        output headers.
    """
    if params is not None and params_file is not None:
        raise ConfigError("give the parameters either as params or as params_file, not both")
    chosen = params if params is not None else params_file
    if name == "rigid":
        from device.models.rigid import RigidOmniModel

        if chosen in PARAM_SETS:
            raise ConfigError(f"the parameter set {chosen!r} belongs to the paper model; the rigid model takes its "
                              "parameters from the URDF or from a FILE written by 'palpate calibrate --model rigid'")
        model: RobotModel = RigidOmniModel(urdf)
        label = "urdf" if chosen is None else str(chosen)
    elif name == "paper":
        from device.models.paper import PaperOmniModel

        model = PaperOmniModel()
        if chosen is None:
            chosen = "sim" if for_simulator else "table-a1"
        label = str(chosen)
        if chosen == "sim":
            chosen = sim_params_file()
        elif chosen == "table-a1":
            chosen = None          # PaperOmniModel's own default is Table A1
    else:
        raise ConfigError(f"unknown robot model {name!r}; choose one of {', '.join(MODEL_NAMES)}")
    if chosen is not None:
        if not Path(chosen).is_file():
            raise ConfigError(f"parameter set {str(chosen)!r} is neither {' nor '.join(PARAM_SETS)} nor an existing "
                              "file (a π file written by 'palpate calibrate')")
        model = apply_params_file(model, chosen)
    model.param_set = label
    return model


def describe(model: RobotModel) -> str:
    """``paper model, parameters table-a1`` — the phrase log lines and output headers use."""
    return f"{model.name} model, parameters {getattr(model, 'param_set', 'default')}"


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
