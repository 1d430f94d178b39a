"""Render the measured figures into the docs: every ``<!-- results:NAME -->`` ... ``<!-- /results:NAME -->``
block of README.md and docs/*.md is rewritten from the JSON a bench, an analysis or ``vdse evaluate`` wrote.

    python bench/render_results.py           # rewrite the blocks
    python bench/render_results.py --check   # exit 1 if a block differs from its JSON (tests/test_results.py)

Sources (``vdse/benchinfo.py`` writes them with the machine, CPU, load and commit):

* ``bench/results/replay_speed.json``        - ``python bench/replay_speed.py``
* ``bench/results/evaluation.json``          - ``vdse evaluate --out DIR`` then ``cp DIR/targets.json bench/results/evaluation.json``
* ``analysis/results/mu_observability.json`` - ``python analysis/mu_observability.py``
* ``analysis/results/gap_sweep.json``        - ``python analysis/gap_sweep.py --cars all``
* ``analysis/results/gap_sweep_1khz.json``   - ``python analysis/gap_sweep.py --cars all --rates 1000 --every 2 --out ...``
* ``bench/results/{startup,pipeline_latency,scale,record_cost,view_latency,flood}.json`` - those benches
  (the ``performance`` block: one row per figure, from whichever of them exist)

A block whose JSON is missing says so (the figure has not been measured on this code).
"""
from __future__ import annotations

import argparse
import json
import math
import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
SOURCES = {
    "replay_speed": REPO / "bench" / "results" / "replay_speed.json",
    "evaluation_targets": REPO / "bench" / "results" / "evaluation.json",
    "evaluation_states": REPO / "bench" / "results" / "evaluation.json",
    "mu_observability": REPO / "analysis" / "results" / "mu_observability.json",
    "gap_sweep": REPO / "analysis" / "results" / "gap_sweep.json",
    "gap_sweep_1khz": REPO / "analysis" / "results" / "gap_sweep_1khz.json",
    "pipeline_latency": REPO / "bench" / "results" / "pipeline_latency.json",
    "scale": REPO / "bench" / "results" / "scale.json",
    "performance": REPO / "bench" / "results",
}
#: The benches of the ``performance`` block, in the order of its rows.
PERFORMANCE = ("replay_speed", "startup", "pipeline_latency", "scale", "record_cost", "view_latency", "flood")
BLOCK = re.compile(r"(<!-- results:(?P<name>[a-z0-9_]+) -->\n)(?P<body>.*?)(<!-- /results:(?P=name) -->)", re.S)


def _f(v, nd=3, unit=""):
    if v is None:
        return "-"
    if isinstance(v, float) and math.isinf(v):
        return "never"
    return f"{v:.{nd}f}{unit}"


def _pct(v, nd=1):
    return "-" if v is None else f"{100 * v:.{nd}f} %"


def provenance(doc: dict) -> str:
    m = doc.get("machine", {})
    load = m.get("load_average")
    return (f"*Measured by `{doc.get('command', '?')}` at `{m.get('commit', '?')}` on {m.get('cpu', '?')} "
            f"({m.get('logical_cpus', '?')} cpus, load {load}), {m.get('time', '?')}.*")


def table(header: list[str], rows: list[list[str]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out)


# ------------------------------------------------------------------------------------------ renderers
def render_replay_speed(doc: dict) -> str:
    f = doc["figures"]
    rows = [
        ["estimator chain (RLS -> ASRCKF -> SP), one core", f"{f['replay_us_per_sample']:.1f} us/sample",
         f"{f['replay_samples_per_s']:,.0f} samples/s", ">= 20,000 samples/s"],
        ["FilterPy UKF predict+update, 3 states", f"{f['ukf_us_per_step']:.1f} us/step", "", ""],
        ["ratio chain / UKF step", f"{f['ratio_to_ukf']:.3f}", "", "<= 0.35"],
        ["`vdse replay` command (read CSV, estimate, write)", "", f"{f['command_samples_per_s']:,.0f} samples/s",
         ""],
    ]
    return table(["what", "cost", "throughput", "target"], rows) + "\n\n" + provenance(doc)


def render_evaluation_targets(doc: dict) -> str:
    targets = doc["figures"]["targets"]
    kinds: dict[str, list[dict]] = {}
    for t in targets:
        kinds.setdefault(t["key"], []).append(t)
    rows = []
    for key, ts in kinds.items():
        n_pass = sum(1 for t in ts if t["passed"] is True)
        n_miss = sum(1 for t in ts if t["passed"] is False)
        n_na = len(ts) - n_pass - n_miss
        missed = [t for t in ts if t["passed"] is False]
        worst = ""
        if missed:
            w = max(missed, key=lambda t: abs((t["value"] if t["value"] is not None else 0) - t["threshold"]))
            worst = f"{w['where']}: {_f(w['value'])} {w['unit']}".strip()
        rows.append([f"`{key}`", f"{ts[0]['sense']} {ts[0]['threshold']:g} {ts[0]['unit']}".strip(), str(n_pass),
                     str(n_miss), str(n_na), worst])
    total_p = sum(1 for t in targets if t["passed"] is True)
    total_m = sum(1 for t in targets if t["passed"] is False)
    cars: dict[str, list[int]] = {}
    for t in targets:
        c = cars.setdefault(t["where"].split(" / ")[1], [0, 0])
        if t["passed"] is not None:
            c[0 if t["passed"] else 1] += 1
    per_car = ", ".join(f"{car} {p} / {m}" for car, (p, m) in cars.items())
    head = (f"{doc['figures'].get('header', '')}\n\n**{total_p} pass, {total_m} miss, "
            f"{len(targets) - total_p - total_m} n/a** (each target per scenario, car and rate, worst seed); "
            f"per car, pass / miss: {per_car}.\n\n")
    return head + table(["target", "bar", "pass", "miss", "n/a", "worst miss"], rows) + "\n\n" + provenance(doc)


def render_evaluation_states(doc: dict) -> str:
    groups = doc["figures"]["groups"]
    by: dict[tuple, dict] = {}
    for g in groups:
        k = (g["scenario"], g["car"])
        d = by.setdefault(k, {})
        for m in ("ASRCKF+SP", "SRCKF+SP"):
            if g["method"] == m:
                for q in ("vx", "beta", "coverage_min"):
                    v = g[q]
                    if v is None:
                        continue
                    cur = d.get((m, q))
                    if cur is None or ((v < cur) if q == "coverage_min" else (v > cur)):
                        d[(m, q)] = v
    rows = []
    for (sc, car), d in by.items():
        rows.append([sc, car, _f(d.get(("ASRCKF+SP", "vx")), 4), _f(d.get(("ASRCKF+SP", "beta")), 3),
                     _pct(d.get(("ASRCKF+SP", "coverage_min"))), _f(d.get(("SRCKF+SP", "vx")), 4),
                     _f(d.get(("SRCKF+SP", "beta")), 3)])
    return (table(["scenario", "car", "v_X RMSE [m/s]", "beta RMSE [deg]", "mu coverage (min wheel)",
                   "SRCKF v_X", "SRCKF beta"], rows)
            + "\n\nWorst over every rate and seed. " + provenance(doc))


def render_mu_observability(doc: dict) -> str:
    f = doc["figures"]
    bounds = f.get("recall_bound", {})
    rows = []
    for sc, by_car in f.items():
        if sc == "recall_bound":
            continue
        for car, cases in by_car.items():
            est = cases.get("estimator", {})
            best = [v for k, v in cases.items() if k.startswith("truth") and k.endswith("e 0.005")]
            best_rec = max((c["recall"]["mean"] for c in best if c["recall"]["mean"] is not None), default=None)
            b = bounds.get(sc, {}).get(car, {})
            def bound(label):
                vals = [v for v in b.get(label, {}).values() if v is not None]
                return (min(vals), sum(vals) / len(vals)) if vals else (None, None)
            b2 = bound("errors 0.02, road 30 m")
            b1 = bound("errors 0.01, road 30 m")
            rows.append([sc, car, _pct(est.get("observable", {}).get("mean")),
                         _pct(est.get("recall", {}).get("mean")), _pct(best_rec),
                         f"{_pct(b2[0])} / {_pct(b2[1])}", f"{_pct(b1[0])} / {_pct(b1[1])}",
                         _seen(est.get("detection")), _seen(cases.get("truth s_v 0.002 s_F 0.005 e 0.005", {}).get("detection"))])
    return (table(["scenario", "car", "observable", "recall, estimator", "recall, truth inputs, e 1/2 %",
                   "bound e 2 % (worst / mean wheel)", "bound e 1 %", "drop seen, estimator",
                   "drop seen, truth s_v 2 mm/s, s_F and e 1/2 %"], rows)
            + "\n\nRecall and observable share: mean over the wheels. Drop seen: the worst delay over the drops "
              "the detection target counts (- none). " + provenance(doc))


def _seen(d: dict | None) -> str:
    if not d or not d.get("drops"):
        return "-"
    return "never" if d["never_seen"] else _f(d["worst_seen"], 2, " s")


def render_gap_sweep(doc: dict) -> str:
    f = doc["figures"]
    truth = "passed_truth" in f         # sweeps from before the figure against the truth lack it
    rows = [[g["scenario"], g["car"], f"{g['rate']:g} Hz", f"{g['cases'] - g['failed']} / {g['cases']}",
             *([f"{g['cases'] - g['failed_truth']} / {g['cases']}"] if truth else []),
             _f(g["recovery_p95"], 2, " s"), _f(g["recovery_max"], 2, " s")] for g in f["groups"]]
    worst = sorted(f["failing"], key=lambda c: -c["error"])[:10]
    fail_rows = [[c["scenario"], c["car"], f"{c['gap']:g} s at {c['t0']:g} s", _f(c["error"], 3, " m/s"),
                  _f(c["recovery"], 2, " s")] for c in worst]
    out = (f"**{f['passed']} of {f['cases']}** cases with v_X within {f['tolerance_mps']:g} m/s of the run without "
           f"the gap from {f['settle_s']:g} s after it (gaps of {', '.join(f'{g:g}' for g in f['gaps_s'])} s "
           f"every {f['every_s']:g} s, seed {f['seed']})"
           + (f"; **{f['passed_truth']} of {f['cases']}** whose v_X error against the truth is at most "
              f"{f['tolerance_mps']:g} m/s larger than without the gap" if truth else "") + ".\n\n"
           + table(["scenario", "car", "rate", "pass", *(["pass vs truth"] if truth else []),
                    "recovery p95", "recovery max"], rows))
    if fail_rows:
        out += ("\n\nThe largest misses:\n\n"
                + table(["scenario", "car", "gap", "v_X off 2 s after", "back within 0.05 m/s after"], fail_rows))
    return out + "\n\n" + provenance(doc)


render_gap_sweep_1khz = render_gap_sweep


def render_pipeline_latency(doc: dict) -> str:
    f = doc["figures"]
    rows = [[k, str(v)] for k, v in f.items() if not isinstance(v, (dict, list))]
    return table(["figure", "value"], rows) + "\n\n" + provenance(doc)


def render_scale(doc: dict) -> str:
    return render_pipeline_latency(doc)


def _perf_rows(name: str, f: dict) -> list[list[str]]:
    """(figure, value, target) rows of one bench's figures for the performance table."""
    g = lambda k, d=None: f.get(k, d)  # noqa: E731
    if name == "replay_speed":
        return [["estimator chain in one process (`vdse replay`'s kernels)", f"{g('replay_samples_per_s'):,.0f} samples/s",
                 ">= 20,000"],
                ["... against one FilterPy UKF step, 3 states, same run", f"{g('ratio_to_ukf'):.3f} x", "<= 0.35"]]
    if name == "startup":
        return [["first run, empty compile cache (`vdse replay`, 1-s log)", f"{g('replay_cold_s'):.1f} s", ""],
                ["warm start (same, cache filled)", f"{g('replay_warm_s'):.1f} s", ""],
                ["a stage serves (liveliness token), warm cache, slowest of three", f"{g('stage_ready_max_s'):.2f} s",
                 f"<= {g('target_ready_s'):g} s"]]
    if name == "pipeline_latency":
        lat, rows = g("latency_ms", {}), []
        rows.append([f"pipeline at {g('rate_hz'):g} Hz: lost", f"{g('lost')} of {g('published')}", "0"])
        rows.append(["... latency sensors -> mu, p50 / p99", f"{lat.get('p50', float('nan')):.2f} / "
                     f"{lat.get('p99', float('nan')):.2f} ms", "<= 1 / 3 ms"])
        if g("ratio_p50") is not None:
            rows.append(["... ratio to a bare 3-hop Zenoh relay, p50 / p99",
                         f"{g('ratio_p50'):.2f} / {g('ratio_p99'):.2f}", "<= 1.5"])
        rows.append(["... CPU of the three stages", f"{g('services_cores'):.2f} cores", "<= 1"])
        hwm = [v.get("vmhwm_mib") for k, v in g("processes", {}).items() if k in ("tire_force_rls", "state_ckf", "mu_sp")]
        if hwm:
            rows.append(["... peak memory per stage (VmHWM)", " / ".join(f"{v:.0f}" for v in hwm) + " MiB", ""])
        return rows
    if name == "scale":
        poll = f" (`--poll-ms {g('poll_ms'):g}`)" if g("poll_ms") else ""
        return [[f"vehicles per process at {g('rate_hz'):g} Hz each, no loss, p99 <= {g('p99_limit_ms'):g} ms{poll}",
                 str(g("vehicles_live")), f">= {g('target')}"]]
    if name == "record_cost":
        return [[f"`vdse record` beside a {g('rate_hz'):g} Hz pipeline: lost", "none" if not g("lost_any") else "some",
                 "0"], ["... recorder CPU", f"{g('recorder_cores'):.3f} cores", f"<= {g('target_cores'):g}"]]
    if name == "view_latency":
        lat = g("latency_ms", {})
        return [[f"`vdse view` at {g('rate_hz'):g} Hz: latency p99 to a WebSocket client (lost {g('lost')})",
                 f"{lat.get('p99', float('nan')):.2f} ms", f"<= {g('target_p99_ms'):g} ms"]]
    if name == "flood":
        q, fl = g("quiet", {}), g("flood", {})
        per_key = min((g("flood_achieved_per_key_per_s") or {"?": 0}).values())
        runs = g("flood_runs") or []
        r99 = [r.get("p99_ms", float("nan")) for r in runs]
        return [[f"round trip p99 of valid samples at {g('rate_hz'):g} Hz, quiet (lost {q.get('lost')})",
                 f"{q.get('p99_ms', float('nan')):.1f} ms", ""],
                [f"... under {per_key:,} malformed messages/s on every key (lost {fl.get('lost')})"
                 + (f", {len(runs)} runs pooled (each run's p99 {min(r99):.1f}-{max(r99):.1f} ms)" if runs else ""),
                 f"{fl.get('p99_ms', float('nan')):.1f} ms", f"<= {g('target_p99_ms', 20):g} ms"]]
    return [[f"{name}: {k}", str(v), ""] for k, v in f.items() if not isinstance(v, (dict, list))]


def render_performance(folder: Path) -> str:
    rows, prov = [], []
    for name in PERFORMANCE:
        p = folder / f"{name}.json"
        if not p.exists():
            rows.append([f"`{name}`", "not measured", ""])
            continue
        doc = json.loads(p.read_text())
        try:
            rows += [r + [f"`{name}`"] for r in _perf_rows(name, doc["figures"])]
        except (KeyError, TypeError, ValueError) as e:
            rows.append([f"`{name}`", f"unreadable figures ({type(e).__name__}: {e})", "", ""])
        m = doc.get("machine", {})
        prov.append(f"`{name}`: `{doc.get('command', '?')}` at `{m.get('commit', '?')}`, load {m.get('load_average')}, "
                    f"{m.get('time', '?')}")
    cpus = {json.loads((folder / f"{n}.json").read_text()).get("machine", {}).get("cpu", "?")
            for n in PERFORMANCE if (folder / f"{n}.json").exists()}
    return (table(["figure", "measured", "target", "bench"], [r if len(r) == 4 else r + [""] for r in rows])
            + "\n\n*Measured on " + (", ".join(sorted(cpus)) or "?") + ".* " + "; ".join(prov) + ".")


RENDERERS = {name: globals()[f"render_{name}"] for name in SOURCES}


def render_block(name: str) -> str:
    src = SOURCES.get(name)
    if src is None:
        return f"(unknown results block {name!r}: bench/render_results.py knows {', '.join(SOURCES)})\n"
    if name == "performance":
        return render_performance(src).rstrip() + "\n"
    if not src.exists():
        where = src.relative_to(REPO) if src.is_relative_to(REPO) else src.name
        return f"(not measured: {where} is missing)\n"
    return RENDERERS[name](json.loads(src.read_text())).rstrip() + "\n"


def render_text(text: str) -> str:
    return BLOCK.sub(lambda m: m.group(1) + render_block(m.group("name")) + m.group(4), text)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="exit 1 if a block is not what its JSON renders")
    a = ap.parse_args(argv)
    stale = []
    for p in DOCS:
        text = p.read_text()
        new = render_text(text)
        if new != text:
            stale.append(p.relative_to(REPO))
            if not a.check:
                p.write_text(new)
    if a.check:
        if stale:
            print("stale results blocks in: " + ", ".join(map(str, stale)) + " (run python bench/render_results.py)")
            return 1
        print("every results block matches its JSON")
        return 0
    print("rewrote " + (", ".join(map(str, stale)) if stale else "nothing (every block was current)"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
