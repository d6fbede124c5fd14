"""``palpate calibrate``: identify π for the rigid-body and/or the paper's model.

On the simulated device the run is in lockstep and the result is compared
with the plant's own base parameters (rigid model) — the check that the
procedure recovers what it should.  On hardware, the same procedure runs in
real time; keep the workspace clear: the arm moves on its own.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from device.backends.registry import available_backends, open_device
from device.backends.sim import SimConfig
from device.calibration import excitation_trajectory, fit_parameters, run_excitation
from device.models.by_name import MODEL_NAMES, make_model


def add_calibrate_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--device", default="sim", choices=available_backends(), help="device backend (default sim)")
    p.add_argument("--model", default="both", choices=[*MODEL_NAMES, "both"], help="model form(s) to fit")
    p.add_argument("--duration", type=float, default=30.0, help="excitation length, s (default 30)")
    p.add_argument("--seed", type=int, default=0, help="seed of the excitation phases (and of the simulator)")
    p.add_argument("-o", "--out", default="calibration", help="output prefix: writes PREFIX-<model>.json")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run_calibrate(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    if args.device == "sim":
        device = open_device("sim", SimConfig(seed=args.seed))
    else:  # hardware backends read their own configuration
        device = open_device(args.device)
    nominal = make_model("rigid")
    traj = excitation_trajectory(device.kinematics, duration=args.duration, dt=device.period, seed=args.seed)
    bar = tqdm(total=traj.t.size, unit="sample", desc="excitation", disable=args.quiet)

    def progress(i: int, n: int) -> None:
        bar.update(i - bar.n)

    with device:
        record = run_excitation(device, traj, nominal, progress=progress)
    bar.close()
    models = list(MODEL_NAMES) if args.model == "both" else [args.model]
    meta = {"device": args.device, "duration_s": args.duration, "seed": args.seed}
    for name in models:
        model = make_model(name)
        reference = None
        if args.device == "sim" and name == "rigid":
            reference = device.plant.params
        result = fit_parameters(record, model, reference=reference, meta=meta)
        path = result.save(Path(f"{args.out}-{name}.json"))
        print(f"{name} model: {len(result.params)} parameters from {result.n_samples} samples -> {path}")
        print(f"  R^2 per joint      {np.array2string(result.r2, precision=5)}")
        print(f"  RMS residual, N.m  {np.array2string(result.rms, precision=5)}")
        print(f"  condition number   {result.condition_number:.3g}")
        if reference is not None:
            rel = result.relative_error()
            big = np.abs(reference) > 1e-2 * np.max(np.abs(reference))
            print(f"  vs the plant's base parameters: max relative error {np.max(rel[big]) * 100:.2f} % on the "
                  f"{int(big.sum())} parameters above 1 % of the largest")
    return 0
