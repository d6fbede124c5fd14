"""``palpate loopback``: the main job — a headless master–slave palpation session on one machine.

Starts launch/loopback.toml (master, slave and the virtual operator, each its
own process, Zenoh peers on loopback with multicast scouting off), lets the
operator visit the phantom's zones — hover, touch, identify — and prints a
summary; ``--report FILE.json`` writes everything: per zone the ground-truth
material, the estimated parameters, the class and whether it differs from
the previous zone; teleoperation statistics (round trip from master publish
to reflected-force arrival, p50/p99; messages sent, received, rejected;
watchdog trips; loop overruns; CPU used by the master and the slave (cores,
every thread); RMS error of the reflected force against the
simulator's true contact force).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

from device.errors import ConfigError
from teleop.nodes.launcher import Supervisor, load_launch_file, secured, with_observers
from teleop.nodes.process import warm_up_compiled_core


def collect(run_dir: Path) -> dict:
    """Merge the processes' statistics files into the report."""
    out = {}
    for role in ("master", "slave", "operator"):
        p = run_dir / f"{role}.json"
        if p.is_file():
            try:
                out[role] = json.loads(p.read_text())
            except json.JSONDecodeError as exc:
                out[role] = {"error": f"unreadable statistics: {exc}"}
    return out


def build_report(parts: dict, seed: int, wall: float, status: int) -> dict:
    op = parts.get("operator", {})
    master = parts.get("master", {})
    slave = parts.get("slave", {})
    zones = []
    for v in op.get("visits", []):
        reply = v.get("reply", {})
        z = reply.get("zone") if reply.get("ok") else None
        d = (z or {}).get("differs_from_previous")
        named = ((z or {}).get("compared_with_named") or {}).get(v["label"]) or []
        zones.append({
            "label": v["label"],
            "material_truth": v["material_truth"],
            "ok": bool(z),
            "error": None if z else reply.get("error"),
            "stopped_by": None if z else reply.get("stopped_by"),   # "safe-hold": the session's fault, not the tissue's
            "class": z["class"] if z else None,
            "correct": bool(z) and z["class"] == v["material_truth"],
            "probability": z["probabilities"].get(z["class"]) if z else None,   # None for "unknown"
            "most_likely": z.get("most_likely") if z else None,
            "novelty_p_value": z.get("novelty_p_value") if z else None,
            "k_l_N_per_mm": z["linear"]["table_units"]["k_l"] if z else None,
            "b_l_Ns_per_mm": z["linear"]["table_units"]["b_l"] if z else None,
            "k_nl_N_per_mm3": z["cubic"]["table_units"]["k_nl"] if z else None,
            "b_nl_Ns_per_mm": z["cubic"]["table_units"]["b_nl"] if z else None,
            "stderr": {"linear": z["linear"]["stderr"], "cubic": z["cubic"]["stderr"]} if z else None,
            "differs_from_previous": None if not d else {"previous": d["label"], "differs": d["differs"], "probability": d.get("probability")},
            "differs_from_earlier_visit": None if not named else {"zone": named[-1]["zone"], "differs": named[-1]["differs"],
                                                                  "probability": named[-1].get("probability")},
            "felt_peak_reflected_N": v.get("felt_peak_reflected_N"),
            "identify_seconds": v.get("identify_seconds"),
            "retries": v.get("retries", 0),
        })
    inbox_m = master.get("estimate_inbox", {})
    inbox_s = slave.get("master_inbox", {})
    teleop = {
        "round_trip_master_publish_to_estimate_arrival_us": master.get("round_trip_us"),
        "master_publish_to_reflected_force_applied_us": master.get("publish_to_applied_us"),
        "messages": {
            "master_sent": master.get("sent", {}),
            "slave_sent": slave.get("sent", {}),
            "master_received_estimates": inbox_m.get("received"),
            "master_rejected": inbox_m.get("rejected"),
            "slave_received_master_states": inbox_s.get("received"),
            "slave_rejected": inbox_s.get("rejected"),
            "slave_refused_other_masters": inbox_s.get("foreign"),   # well-formed, from a master it does not follow
            "slave_stale_dropped": inbox_s.get("stale"),
            "slave_lost_master_states": inbox_s.get("gaps"),
        },
        "watchdog_trips": slave.get("watchdog_trips"),
        "loop_overruns": {"master": master.get("overruns"), "slave": slave.get("overruns")},
        "loop_cycles": {"master": master.get("cycles"), "slave": slave.get("cycles")},
        "slave_cycle_compute_us": slave.get("cycle_compute_us"),
        "master_cycle_compute_us": master.get("cycle_compute_us"),
        "reflected_vs_true_force_rms_N": master.get("reflected_vs_true_force_rms_N"),
        "estimate_vs_true_force_in_contact_rms_N": (slave.get("estimate_vs_truth_in_contact_N") or {}).get("rms"),
        "force_clamped_cycles": slave.get("force_clamped_cycles"),
        "max_reflected_force_N": master.get("max_reflected_N"),
        "cpu_cores": cpu_report(master, slave),
    }
    return {"schema_version": 1, "seed": seed, "status": status, "wall_time_s": wall,
            "ended_by": op.get("ended_by"), "cut_short": op.get("cut_short"), "zones": zones, "teleop": teleop,
            "processes": parts}


def cpu_report(master: dict, slave: dict) -> dict:
    """Cores used per second of session (every thread of each process, from getrusage and /proc)."""
    out = {}
    for role, stats in (("master", master), ("slave", slave)):
        cpu = stats.get("cpu") or {}
        if "cores" in cpu:
            out[role] = {"total": cpu["cores"], "loop_thread": cpu["loop_thread_cores"],
                         "other_threads": cpu["other_threads_cores"]}
    if len(out) == 2:
        out["master_plus_slave"] = out["master"]["total"] + out["slave"]["total"]
    steal = (slave.get("cpu") or {}).get("machine_steal")
    if steal is not None:
        out["machine_steal"] = steal     # the hypervisor's share of the machine during the session
    return out


def print_summary(report: dict, stream=sys.stdout) -> None:
    w = stream.write
    w("\nloopback session summary\n")
    w(f"{'zone':5s} {'truth':15s} {'class':15s} {'P':>6s} {'k_l N/mm':>9s} {'k_nl N/mm3':>11s} {'differs from previous':>22s}\n")
    for z in report["zones"]:
        if not z["ok"]:
            w(f"{z['label']:5s} {z['material_truth']:15s} identification failed: {z['error']}\n")
            continue
        d = z["differs_from_previous"]
        dtxt = "–" if d is None else f"{'yes' if d['differs'] else 'no'} vs {d['previous']} (P={d['probability']:.2f})"
        mark = "" if z["correct"] else "  (wrong)"
        e = z.get("differs_from_earlier_visit")
        if e is not None:
            mark += f"; same zone as {e['zone']}: {'differs' if e['differs'] else 'same tissue'} (P={e['probability']:.2f})"
        p = z["probability"] if z["probability"] is not None else float("nan")
        w(f"{z['label']:5s} {z['material_truth']:15s} {z['class']:15s} {p:6.3f} {z['k_l_N_per_mm']:9.4f} "
          f"{z['k_nl_N_per_mm3']:11.4f} {dtxt:>22s}{mark}\n")
    t = report["teleop"]
    rtt = t["round_trip_master_publish_to_estimate_arrival_us"] or {}
    e2e = t["master_publish_to_reflected_force_applied_us"] or {}
    m = t["messages"]
    w(f"round trip master publish -> estimate arrival: p50 {rtt.get('p50', float('nan')) / 1e3:.2f} ms, "
      f"p99 {rtt.get('p99', float('nan')) / 1e3:.2f} ms; publish -> reflected force applied p50 "
      f"{e2e.get('p50', float('nan')) / 1e3:.2f} ms, p99 {e2e.get('p99', float('nan')) / 1e3:.2f} ms\n")
    w(f"messages: master sent {m['master_sent'].get('state')}, slave received {m['slave_received_master_states']} "
      f"(rejected {m['slave_rejected']}, from another master {m['slave_refused_other_masters']}, lost "
      f"{m['slave_lost_master_states']}); slave sent estimates "
      f"{m['slave_sent'].get('estimate')}, master received {m['master_received_estimates']} (rejected {m['master_rejected']})\n")
    rms = t["reflected_vs_true_force_rms_N"]
    w(f"watchdog trips {t['watchdog_trips']}, loop overruns master {t['loop_overruns']['master']} / slave "
      f"{t['loop_overruns']['slave']} of {t['loop_cycles']['master']} / {t['loop_cycles']['slave']} cycles; "
      f"reflected vs true contact force RMS {'–' if rms is None else f'{rms:.3f} N'}\n")
    cpu = t.get("cpu_cores") or {}
    if "master_plus_slave" in cpu:
        m_, s_ = cpu["master"], cpu["slave"]
        w(f"CPU: master {m_['total']:.2f} cores (loop {m_['loop_thread']:.2f}, Zenoh and others "
          f"{m_['other_threads']:.2f}), slave {s_['total']:.2f} (loop {s_['loop_thread']:.2f}, others "
          f"{s_['other_threads']:.2f}); master + slave {cpu['master_plus_slave']:.2f} of {os.cpu_count()} cores"
          + (f"; CPU time stolen by the hypervisor {100 * cpu['machine_steal']:.1f} %" if cpu.get("machine_steal") else "")
          + "\n")
    retries = sum(z.get("retries") or 0 for z in report["zones"])
    n_ok = sum(z["ok"] for z in report["zones"])
    n_right = sum(z["correct"] for z in report["zones"])
    w(f"{n_ok}/{len(report['zones'])} zones identified, {n_right} classified as their true material"
      + (f" ({retries} palpation{'s' if retries != 1 else ''} repeated after a safe-hold)" if retries else "")
      + f"; {report['wall_time_s']:.1f} s"
      + (f" (--duration reached{'; the visit of zone ' + report['cut_short'] + ' was cut short' if report.get('cut_short') else ''})"
         if report.get("ended_by") == "duration" else "") + "\n")


#: the longest a session without --duration may take before the supervisor stops it (a hang guard), s
ONE_PASS_LIMIT = 600.0
#: after --duration, the time the processes have to start up and to stop, s (a hang guard)
STARTUP_AND_STOP = 60.0


def fresh_keys(directory: Path) -> Path:
    """A new session authority and one certificate per role in ``directory`` (which must not hold keys yet:
    key material is never replaced silently); returns ``directory``."""
    from teleop.security.keys import init_keys

    if directory.exists() and any(directory.iterdir()):
        raise ConfigError(f"{directory} already holds files: a secure loopback makes fresh keys there; remove the "
                          "folder or give another --run-dir")
    init_keys(directory)
    return directory


def loopback(duration: float | None = None, report_path: str | None = None, seed: int = 0, view: bool = False,
             record: str | None = None, launch_file: str = "loopback", stream=sys.stdout,
             foxglove: int | None = None, ros2: str | None = None, run_dir: str | Path | None = None,
             secure: bool = False) -> dict:
    """Run the main job; returns its report (see :func:`build_report`).

    Parameters
    ----------
    run_dir : the folder for the session's files (statistics, ``endpoints.json``, ``keys/``); None: a temporary
        one, removed at the end
    secure : mutual TLS and the session's access rules, with fresh certificates in ``run_dir/keys``
    duration : None: the operator visits each zone once and the session ends; a number S > 0: the operator
        goes through the zones again and again and the session ends S seconds after the operator started
        (``palpate operator --duration``: no visit starts that would not end by then; one still running is
        abandoned and the slave, stopped first, zeroes its torques), s
    """
    if duration is not None and not (duration > 0 and math.isfinite(duration)):
        raise ConfigError(f"--duration must be a positive number of seconds, got {duration:g}")
    lf = with_observers(load_launch_file(launch_file), view, record, foxglove, ros2)
    if run_dir is not None:
        Path(run_dir).mkdir(parents=True, exist_ok=True)
    with contextlib.ExitStack() as stack:
        if run_dir is None:
            run_dir = stack.enter_context(tempfile.TemporaryDirectory(prefix="palpate-loopback-"))
        run_dir = Path(run_dir)
        if secure:
            lf = secured(lf, fresh_keys(run_dir / "keys"))
        extra = {"operator": [] if duration is None else ["--duration", f"{duration:g}", "--repeat"]}
        sup = Supervisor(lf, seed=seed, run_dir=run_dir, extra=extra, stream=stream)
        t_warm = warm_up_compiled_core()
        if t_warm > 2.0:
            stream.write(f"[loopback] compiled the control loops' numba kernels in {t_warm:.0f} s (once after an "
                         "install; later runs load them from the cache)\n")
        how = f"mutual TLS and access rules, certificates in {lf.keys}" if lf.keys else "plain TCP"
        stream.write(f"[loopback] session {sup.session!r}: master, slave and operator on loopback (seed {seed}; "
                     f"{how}); endpoints in {run_dir / 'endpoints.json'}\n")
        t0 = time.monotonic()
        sup.start()
        status = sup.wait(timeout=ONE_PASS_LIMIT if duration is None else duration + STARTUP_AND_STOP)
        wall = time.monotonic() - t0
        report = build_report(collect(run_dir), seed, wall, status)
    if report_path:
        Path(report_path).write_text(json.dumps(report, indent=2) + "\n")
    return report
