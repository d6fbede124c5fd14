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
simulator's true contact force); ``network`` (the link's configured
impairment, the measured round trip, samples lost) and ``passivity`` (per
port: energy dissipated by its controller, the fraction of periods it acted,
the minimum observed energy; the slave tip's oscillation in contact).

``--delay-ms D --jitter-ms J --loss P`` put a link (``palpate link``,
docs/network.md) between master and slave: the master reaches the slave only
through it.  Jitter spreads the samples' arrival by up to 2 J, so the slave's
watchdog timeout and the master's force fade are lengthened by 2 J (the
safe-hold then comes within 20 + 2 J ms of a real loss).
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
from teleop.nodes.launcher import LinkSpec, Supervisor, load_launch_file, secured, with_link, with_observers
from teleop.nodes.process import warm_up_compiled_core


def option_values(lf, role: str, option: str, n: int) -> list[float] | None:
    """The ``n`` numbers after the last ``option`` in the launch file's command of ``role`` (None if absent)."""
    for p in lf.processes:
        if p.role == role:
            words = p.command
            at = [i for i, w in enumerate(words) if w == option]
            if at and at[-1] + n < len(words):
                return [float(w) for w in words[at[-1] + 1 : at[-1] + 1 + n]]
    return None


def jitter_settings(lf, jitter: float) -> tuple[float, list[float]]:
    """The slave's watchdog timeout and the master's force fade for a link with ±``jitter`` (s): the launch file's
    own values (or the defaults) plus 2 × the jitter, ms."""
    from teleop.control.modes import SlaveConfig
    from teleop.nodes.master import MasterConfig

    wd = (option_values(lf, "slave", "--watchdog-ms", 1) or [SlaveConfig().watchdog_timeout * 1e3])[0]
    fade = option_values(lf, "master", "--fade-ms", 2) or [x * 1e3 for x in MasterConfig().fade]
    return wd + 2e3 * jitter, [x + 2e3 * jitter for x in fade]


def collect(run_dir: Path) -> dict:
    """Merge the processes' statistics files into the report."""
    out = {}
    for role in ("master", "slave", "operator", "link", "link-udp"):
        p = run_dir / f"{role}.json"
        if p.is_file():
            try:
                out[role] = json.loads(p.read_text())
            except json.JSONDecodeError as exc:
                out[role] = {"error": f"unreadable statistics: {exc}"}
    return out


def build_report(parts: dict, seed: int, wall: float, status: int, network: dict | None = None) -> dict:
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
        "watchdog_trip_context": trip_context(master, slave),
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
            "network": network_report(parts, network), "passivity": passivity_report(master, slave),
            "processes": parts}


#: the stretch before a trip (s) in which a loop's stall is reported beside it (the silence is at most ~20 ms)
TRIP_WINDOW = 0.030


def trip_context(master: dict, slave: dict) -> list[dict]:
    """Each safe-hold the slave's watchdog caused (its newest mode changes), with the master's and the slave's
    late cycle starts (``RateLoop``: their five worst of the session and their newest 64 stalls of 2 ms or
    more) whose stall overlaps the ``TRIP_WINDOW`` before it.  A late start at time t_s, late by L, means the
    loop did not run from t_s − L to t_s; a stall overlaps the window if t_s − L ≤ t_trip and
    t_s ≥ t_trip − TRIP_WINDOW.

    A master stall about as long as the silence says the master's loop did not run (its CPU stalled:
    docs/performance.md, "Who ran instead"); a slave stall too says the whole machine stopped; no master stall
    says the master stopped or died, or its samples were held up on the way.  All times are CLOCK_MONOTONIC
    (one machine); across hosts each process's are on its own clock and the comparison means nothing."""
    out = []
    for change in slave.get("recent_mode_changes") or []:
        if change.get("to") != "SAFE_HOLD":   # entered on a watchdog trip only
            continue
        t = change["t"]
        near = {}
        for role, stats in (("master", master), ("slave", slave)):
            starts = {(w["late_ms"], w["t"]) for w in (stats.get("worst_late_starts") or []) +
                      (stats.get("recent_stalls") or [])}   # the same start may be in both
            near[role] = [round(late, 1) for late, ts in sorted(starts, reverse=True)
                          if ts - 1e-3 * late <= t and ts >= t - TRIP_WINDOW]
        out.append({"t": t, "why": change["why"], "master_stalls_ms": near["master"],
                    "slave_stalls_ms": near["slave"]})
    return out


def network_report(parts: dict, network: dict | None) -> dict:
    """The link's configured impairment, the round trip measured by echo, and the samples lost each way."""
    master, slave = parts.get("master", {}), parts.get("slave", {})
    rtt = master.get("round_trip_us") or {}
    links = {}
    for role in ("link", "link-udp"):
        st = parts.get(role)
        if st:
            links[role] = {d: {k: st.get(d, {}).get(k) for k in ("unit", "in", "out", "dropped", "reordered", "delay_ms")}
                           for d in ("forward", "backward")}
    return {
        "configured": network,   # None: master and slave linked directly (loopback)
        # master publish -> the estimate echoing it arrives, on the master's clock alone (valid across hosts)
        "round_trip_ms": {k: (v / 1e3 if k != "n" else v) for k, v in rtt.items()},
        "samples_lost": {"master_states_at_slave": (slave.get("master_inbox") or {}).get("gaps"),
                         "estimates_at_master": (master.get("estimate_inbox") or {}).get("gaps")},
        "link": links or None,
    }


def passivity_report(master: dict, slave: dict) -> dict:
    """Per port: the controller on or off, the energy it dissipated, the fraction of periods it acted, the observed
    energy (its minimum while the loop was closed: negative means the network created that much) and the energy
    the network created (summed over the stretches of closed loop); the slave tip's oscillation in contact."""
    ports = {}
    for role, stats in (("master", master), ("slave", slave)):
        p = stats.get("passivity")
        if p:
            ports[role] = {k: p.get(k) for k in ("controller", "dissipated_J", "active_fraction",
                                                 "min_observed_energy_J", "network_created_J", "observed_energy_J",
                                                 "energy_in_J", "energy_out_J")}
            if role == "slave":
                ports[role]["max_position_drift_m"] = p.get("max_position_drift_m")
            else:
                ports[role]["controller_force_rms_N"] = p.get("controller_force_rms_N")
                ports[role]["controller_force_max_N"] = p.get("controller_force_max_N")
    created = sum(p.get("network_created_J") or 0.0 for p in ports.values())
    osc = slave.get("contact_oscillation") or {}
    return {**ports, "network_created_energy_J": created if ports else None,
            "contact_oscillation": {"rms_mm": None if osc.get("rms_m") is None else osc["rms_m"] * 1e3,
                                    "peak_mm": None if osc.get("peak_m") is None else osc["peak_m"] * 1e3,
                                    "samples": osc.get("samples")}}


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
    for c in t.get("watchdog_trip_context") or []:
        m_late, s_late = c["master_stalls_ms"], c["slave_stalls_ms"]
        w(f"  trip: {c['why']}; " + (f"the master's loop stalled {max(m_late):.1f} ms then" if m_late else
                                     "the master's loop did not stall then (it stopped or died, or its samples "
                                     "were held up on the way)")
          + (f", the slave's {max(s_late):.1f} ms" if s_late else "") + "\n")
    cpu = t.get("cpu_cores") or {}
    if "master_plus_slave" in cpu:
        m_, s_ = cpu["master"], cpu["slave"]
        w(f"CPU: master {m_['total']:.2f} cores (loop {m_['loop_thread']:.2f}, Zenoh and others "
          f"{m_['other_threads']:.2f}), slave {s_['total']:.2f} (loop {s_['loop_thread']:.2f}, others "
          f"{s_['other_threads']:.2f}); master + slave {cpu['master_plus_slave']:.2f} of {os.cpu_count()} cores"
          + (f"; CPU time stolen by the hypervisor {100 * cpu['machine_steal']:.1f} %" if cpu.get("machine_steal") else "")
          + "\n")
    net, pas = report.get("network") or {}, report.get("passivity") or {}
    if net.get("configured"):
        c, lost = net["configured"], net["samples_lost"]
        w(f"network: {c['delay_ms']:g} ms each way ± {c['jitter_ms']:g} ms, {c['loss_percent']:g} % lost "
          f"({c['link']}); master states lost {lost['master_states_at_slave']}, estimates lost "
          f"{lost['estimates_at_master']}\n")
    if "master" in pas and "slave" in pas:
        m_, s_ = pas["master"], pas["slave"]
        osc = pas["contact_oscillation"]
        on = "on" if m_["controller"] and s_["controller"] else "off" if not (m_["controller"] or s_["controller"]) else "partly on"
        w(f"passivity control {on}: dissipated master {1e3 * m_['dissipated_J']:.1f} mJ / slave "
          f"{1e3 * s_['dissipated_J']:.1f} mJ, acting {100 * m_['active_fraction']:.1f} % / "
          f"{100 * s_['active_fraction']:.1f} % of periods; minimum observed energy {1e3 * m_['min_observed_energy_J']:.1f} / "
          f"{1e3 * s_['min_observed_energy_J']:.1f} mJ; slave tip oscillation in contact "
          + ("–" if osc["rms_mm"] is None else f"RMS {osc['rms_mm']:.3f} mm, peak {osc['peak_mm']:.2f} mm") + "\n")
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
             secure: bool = False, delay: float = 0.0, jitter: float = 0.0, loss: float = 0.0,
             passivity: bool = True, operator: list[str] | None = None) -> dict:
    """Run the main job; returns its report (see :func:`build_report`).

    Parameters
    ----------
    run_dir : the folder for the session's files (statistics, ``endpoints.json``, ``keys/``); None: a temporary
        one, removed at the end
    secure : mutual TLS and the session's access rules, with fresh certificates in ``run_dir/keys``
    delay, jitter, loss : a link between master and slave (module docstring): one-way delay and jitter each way,
        s; the fraction of the 1 kHz stream samples lost each way (over UDP beside the TCP link); all 0: none
    passivity : the passivity controllers of master and slave on (the observers run either way)
    operator : more options for the scripted operator (``palpate operator``'s, e.g. ``["--touch-hold", "3"]``)
    duration : None: the operator visits each zone once and the session ends; a number S > 0: the operator
        goes through the zones again and again and the session ends S seconds after the operator started
        (``palpate operator --duration``: no visit starts that would not end by then; one still running is
        abandoned and the slave, stopped first, zeroes its torques), s
    """
    if duration is not None and not (duration > 0 and math.isfinite(duration)):
        raise ConfigError(f"--duration must be a positive number of seconds, got {duration:g}")
    lf = with_observers(load_launch_file(launch_file), view, record, foxglove, ros2)
    extra: dict[str, list[str]] = {"master": [], "slave": []}
    network = None
    for name, value, scale in (("--delay-ms", delay, 1e3), ("--jitter-ms", jitter, 1e3), ("--loss", loss, 100)):
        if not (math.isfinite(value) and value >= 0):
            raise ConfigError(f"{name} must be a finite number ≥ 0, got {value * scale:g}")
    if loss > 1.0:
        raise ConfigError(f"--loss is a percentage of the samples, 0-100, got {100 * loss:g}")
    if delay or jitter or loss:
        spec = LinkSpec(between=("master", "slave"), delay=(delay, delay), jitter=(jitter, jitter), loss=(loss, loss))
        lf = with_link(lf, spec)
        network = {"delay_ms": delay * 1e3, "jitter_ms": jitter * 1e3, "loss_percent": loss * 100,
                   "link": "tcp + udp" if spec.uses_udp else "tcp", "impairments_after_s": spec.start_after}
        if jitter:   # arrivals spread by up to 2 J: neither the watchdog nor the fade may take that for a loss
            wd, fade = jitter_settings(lf, jitter)
            extra["slave"] += ["--watchdog-ms", f"{wd:g}"]
            extra["master"] += ["--fade-ms", *(f"{x:g}" for x in fade)]
            network.update(watchdog_ms=wd, fade_ms=fade)
    if not passivity:
        extra["master"].append("--no-passivity")
        extra["slave"].append("--no-passivity")
    if run_dir is not None:
        Path(run_dir).mkdir(parents=True, exist_ok=True)
    with contextlib.ExitStack() as stack:
        if run_dir is None:
            run_dir = stack.enter_context(tempfile.TemporaryDirectory(prefix="palpate-loopback-"))
        run_dir = Path(run_dir)
        if secure:
            lf = secured(lf, fresh_keys(run_dir / "keys"))
        extra["operator"] = ([] if duration is None else ["--duration", f"{duration:g}", "--repeat"]) + list(operator or [])
        sup = Supervisor(lf, seed=seed, run_dir=run_dir, extra=extra, stream=stream)
        t_warm = warm_up_compiled_core()
        if t_warm > 2.0:
            stream.write(f"[loopback] compiled the control loops' numba kernels in {t_warm:.0f} s (once after an "
                         "install; later runs load them from the cache)\n")
        how = f"mutual TLS and access rules, certificates in {lf.keys}" if lf.keys else "plain TCP"
        stream.write(f"[loopback] session {sup.session!r}: master, slave and operator on loopback (seed {seed}; "
                     f"{how}); endpoints in {run_dir / 'endpoints.json'}\n")
        if network is not None:
            stream.write(f"[loopback] master -> slave through a link: {network['delay_ms']:g} ms each way, jitter ± "
                         f"{network['jitter_ms']:g} ms, {network['loss_percent']:g} % lost ({network['link']}"
                         + (f"; impairments from {network['impairments_after_s']:g} s on" if network['impairments_after_s']
                            else "") + (f"; watchdog {network['watchdog_ms']:g} ms, force fade "
                                        f"{network['fade_ms'][0]:g}-{network['fade_ms'][1]:g} ms" if jitter else "")
                         + f"); passivity control {'on' if passivity else 'off'}\n")
        t0 = time.monotonic()
        sup.start()
        status = sup.wait(timeout=ONE_PASS_LIMIT if duration is None else duration + STARTUP_AND_STOP)
        wall = time.monotonic() - t0
        report = build_report(collect(run_dir), seed, wall, status, network)
    if report_path:
        Path(report_path).write_text(json.dumps(report, indent=2) + "\n")
    return report
