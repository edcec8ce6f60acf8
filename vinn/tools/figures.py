"""The figures of today: each benchmark's current run (results/bench_*.json, written by
`vinn bench ... --json --record FILE`) as one table, written into docs/performance.md
between its markers, with the run that made each row (date, commit, machine).

`vinn figures` rewrites the table; `vinn figures --check` fails where the document and
the results disagree (the suite runs it), so the document cannot drift from the runs."""
from __future__ import annotations

import datetime as dt
import json
import os
import platform
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

BEGIN, END = "<!-- figures: begin (vinn figures writes this table) -->", "<!-- figures: end -->"
Row = tuple[str, str]  # what, the figure


def machine() -> str:
    """The CPU in a line: model, cores the process may use, the vector units that decide
    which kernels run (AVX-512, bf16, AMX)."""
    model, flags = platform.processor() or platform.machine(), set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name":
                model = value.strip()
            elif key.strip() == "flags":
                flags = set(value.split())
    except OSError:
        pass
    units = [u for u, f in (("AVX2", "avx2"), ("AVX-512", "avx512f"), ("bf16", "avx512_bf16"), ("AMX", "amx_tile"))
             if f in flags]
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return f"{model}, {cores} cores, {' '.join(units) or 'no AVX2'}"


def run_record(argv: list[str]) -> dict:
    """Which run: the command, the code's commit (and whether it had changes), the date, the machine."""
    def git(*args: str) -> str:
        try:
            return subprocess.run(["git", *args], capture_output=True, text=True, timeout=10,
                                  cwd=Path(__file__).resolve().parents[2]).stdout.strip()
        except OSError:
            return ""
    commit = git("rev-parse", "--short", "HEAD")
    if commit and git("status", "--porcelain", "--untracked-files=no", "--", ".", ":!results", ":!docs"):
        commit += "+changes"
    shown = [a for i, a in enumerate(argv) if a != "--json" and "--record" not in (a, argv[i - 1] if i else "")]
    return {"command": "vinn " + " ".join(shown), "commit": commit or "unknown",
            "date": dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d"), "machine": machine(),
            "python": platform.python_version()}


def _k(n: float) -> str:
    return f"{n:,.0f}"


def _avatars(n: int) -> str:
    return f"{n:,} avatar{'s' * (n > 1)}"


def engine(d: dict) -> Iterator[Row]:
    for r in d["results"]:
        yield (f"engine, {_avatars(r['avatars'])} ({r['dtype']}, {r['phase_function']})",
               f"{_k(r['frames_per_s'])} avatar-frames/s, tick p50 {r['p50_ms']:.2f} ms")


def peers(d: dict, what: str = "against the peers", peak: bool = True) -> Iterator[Row]:
    rows = [r for r in d["results"] if isinstance(r["avatars"], int)]
    gemm = [r for r in d["results"] if not isinstance(r["avatars"], int)]
    for n in sorted({r["avatars"] for r in rows}):
        at = [r for r in rows if r["avatars"] == n]
        tick = next(r for r in at if r["runner"] == "engine tick")
        others = [r for r in at if r["runner"] not in ("engine tick", "engine network")]
        best = max(others, key=lambda r: r["avatar_frames_per_s"])
        ratio = tick["avatar_frames_per_s"] / best["avatar_frames_per_s"]
        if n == 1:
            yield (f"{what}, 1 avatar", f"engine tick {tick['ms']:.3f} ms, best peer ({best['runner']}) "
                                        f"{best['ms']:.3f} ms: {tick['ms'] / best['ms']:.2f} times as long")
            continue
        yield (
            f"{what}, {_avatars(n)}",
            f"engine tick {_k(tick['avatar_frames_per_s'])} avatar-frames/s, best peer ({best['runner']}) "
            f"{_k(best['avatar_frames_per_s'])}: tick / best {ratio:.2f}",
        )
    if gemm and peak:
        yield "the machine's practical peak", ", ".join(
            f"{r['runner'].replace(' (peak)', '')} {r['gflop_per_s']:,.0f} GFLOP/s" for r in gemm)


def tiers(d: dict) -> Iterator[Row]:
    rows = d["results"]
    for n in sorted({r["avatars"] for r in rows}):
        at = {r["model"]: r for r in rows if r["avatars"] == n}
        yield (f"tiers, {_avatars(n)}",
               ", ".join(f"{m} {_k(r['avatar_frames_per_s'])}" for m, r in at.items()) + " avatar-frames/s")


def serve(d: dict) -> Iterator[Row]:
    for r in d.get("realtime", []):
        yield (f"service, {r['streams']} real-time stream{'s' * (r['streams'] > 1)}",
               f"{r['frames_per_s_per_stream']:.1f} fps each, interval p99 {r['p99_interval_ms']:.1f} ms")
    for r in d.get("mixed", []):
        yield (f"service, {r['streams']} real-time streams beside a crowd of {r['beside_crowd_of']:,}",
               f"interval p99 {r['p99_interval_ms']:.1f} ms; the crowd {r['crowd_ticks_per_s']:.1f} ticks/s")
    steered = {"controls": ", every avatar steered each tick by CrowdControl",
               "packed": ", every avatar steered each tick by packed velocities"}
    for r in d.get("crowd", []):
        yield (f"service, a lockstep crowd of {r['avatars']:,}{steered.get(r.get('steered_by'), '')}",
               f"{r['ticks_per_s']:.1f} ticks/s, tick p99 {r['p99_tick_ms']:.1f} ms")
    if c := d.get("clips"):
        yield (f"service, a {c['clip_seconds']:g} s clip (POST /clips)", f"p50 {c['p50_ms']:.0f} ms")


def train(d: dict) -> Iterator[Row]:
    for r in d["results"]:
        yield (f"training, {r['dtype']}, batch {r['batch']}", f"{_k(r['samples_per_s'])} samples/s")


def soak(d: dict) -> Iterator[Row]:
    yield (f"soak, {d['seconds']:g} s of churning sessions", f"resident {d['rss_mb_warm']:.0f} MB warm, "
           f"{d['rss_mb_max']:.0f} MB at most, trend {d['rss_trend_mb_per_hour_second_half']:+.1f} MB/h; "
           f"{d['live_sessions_after']:g} sessions left after")


def retarget(d: dict) -> Iterator[Row]:
    for r in d["results"]:
        yield (f"retargeting onto {r['rig']} ({r['gait']})",
               f"foot skate {r['skate_per_leg'] / r['source_skate_per_leg']:.2f} of the source's, "
               f"{r['ms_per_clip_frame']:.4f} ms per clip frame")


def isolation(d: dict) -> Iterator[Row]:
    for case, w in d["bystander"].items():
        figure = f"{w['fps']:.1f} fps, interval p99 {w['p99_interval_ms']:.1f} ms, longest gap {w['max_gap_ms']:.0f} ms"
        yield ("a real-time bystander alone" if case == "alone" else f"a real-time bystander through {case}"), figure
    yield ("another client's 1 s clip behind one client's burst of 8", f"{d['other_clients_1s_clip_latency_s']:.2f} s")


TABLES: dict[str, Callable[[dict], Iterator[Row]]] = {
    "engine": engine, "peers": peers,
    "peers_block": lambda d: peers(d, "against the peers, each runner in runs of calls", peak=False),
    "tiers": tiers, "serve": serve, "train": train, "soak": soak,
    "retarget": retarget, "isolation": isolation}


def table(results: Path) -> str:
    """The markdown tables of every current run under `results` (results/bench_NAME.json):
    the figures, each naming its run, then the runs."""
    figures = ["| benchmark | figure | run |", "| --- | --- | --- |"]
    runs = ["| run | date | commit | machine | command |", "| --- | --- | --- | --- | --- |"]
    for name, rows in TABLES.items():
        f = results / f"bench_{name}.json"
        if not f.exists():
            continue
        d = json.loads(f.read_text())
        run = d.get("run", {})
        figures += [f"| {what} | {figure} | {name} |" for what, figure in rows(d)]
        runs.append(f"| {name} | {run.get('date', '?')} | {run.get('commit', '?')} | "
                    f"{run.get('machine', 'not recorded')} | `{run.get('command', '?')}` |")
    return "\n".join(figures) + "\n\n" + "\n".join(runs)


def rewrite(doc: str, results: Path) -> str:
    i, j = doc.index(BEGIN) + len(BEGIN), doc.index(END)
    return doc[:i] + "\n" + table(results) + "\n" + doc[j:]


def main(argv: list[str] | None = None) -> int:
    import argparse
    p = argparse.ArgumentParser(prog="vinn figures", description=__doc__.split("\n\n")[0])
    p.add_argument("--results", default="results")
    p.add_argument("--doc", default="docs/performance.md")
    p.add_argument("--check", action="store_true", help="fail where the document's table is not the results'")
    a = p.parse_args(argv)
    doc = Path(a.doc).read_text()
    new = rewrite(doc, Path(a.results))
    if a.check:
        if new != doc:
            print(f"{a.doc}: its table of figures is not that of {a.results}/bench_*.json; run `vinn figures`",
                  file=sys.stderr)
            return 1
        return 0
    Path(a.doc).write_text(new)
    return 0
