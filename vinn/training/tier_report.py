"""A cheaper tier judged against the model it was distilled from, by the client-side checks:
speed fidelity, velocity direction, stand and stop, seed spread, foot skate, rotations
consistent with positions; each within 10 % of the teacher's figure.

A figure where smaller is better passes at up to 1.1 times the teacher's (or within its
floor, the size below which a difference does not show: a drift of 0.3 cm, half a
degree); a spread passes at 0.9 of the teacher's or more (less variety is the failure);
a speed within 10 % either way. Read from `vinn motion-report`'s motion and steering figures.
"""
from __future__ import annotations

import numpy as np

LOWER, SPREAD, NEAR = "lower", "spread", "near"  # how a check compares: at most, at least, either way


def _steer(f: dict) -> dict[str, tuple[str, float, float]]:
    """name -> (kind, value, floor) from one model's steering figures."""
    dirs, speeds = f["directions"].values(), f["speeds"].values()
    return {
        "speed fidelity: worst seed's error over the commanded speeds": (LOWER, max(s["error"] for s in speeds), 0.02),
        "speed fidelity: mean of each speed's median error": (
            LOWER, float(np.mean([abs(s["speed"] / float(k) - 1) for k, s in f["speeds"].items()])), 0.01),
        "velocity direction: largest error, 10 cases (deg)": (LOWER, max(d["direction_error_deg"] for d in dirs), 0.5),
        "velocity off the facing: worst seed's speed error": (LOWER, max(d["speed_error"] for d in dirs), 0.02),
        "stand: ankle bob (cm)": (LOWER, f["stand"]["ankle_bob_cm"], 0.3),
        "stand: drift over 6 s (cm)": (LOWER, f["stand"]["drift_cm"], 0.3),
        "stop: hips' largest deceleration (m/s^2)": (LOWER, f["stop"]["max_decel"], 0.1),
        "stop: distance (m)": (NEAR, f["stop"]["distance"], 0.05),
        "stop: fastest foot in contact (m/s)": (LOWER, f["stop"]["contact_foot_speed"], 0.1),
        "goals: hips from the goal, worst (m)": (LOWER, max(g["hips_distance"] for g in f["goals"].values()), 0.03),
    }


def _motion(s: dict, name: str) -> dict[str, tuple[str, float, float]]:
    """name -> (kind, value, floor) from the motion summary's figures of one model."""
    out = {}
    for gait in ("walk", "run"):
        seeds = s["spread"][gait][f"{name} seeds"]
        out[f"seed spread, {gait}: cadence (steps/min)"] = (SPREAD, seeds["cadence"], 0.5)
        out[f"seed spread, {gait}: hand swing (cm)"] = (SPREAD, seeds["hand_swing"], 0.5)
        g = s["per_gait"][gait][name]
        out[f"foot skate, {gait}: on contact (cm/frame)"] = (LOWER, g["skate_contact"], 0.03)
        out[f"{gait}: speed told {gait} (m/s)"] = (NEAR, g["speed"], 0.02)
    gap = s["fk_gap"][name]
    out["rotations against positions: gap p50 (cm)"] = (LOWER, gap["p50"], 0.2)
    out["rotations against positions: gap p99 (cm)"] = (LOWER, gap["p99"], 0.5)
    out["stand: drift in a clip (cm)"] = (LOWER, s["stand"][name]["drift_cm"], 0.3)
    return out


def _passes(kind: str, teacher: float, student: float, floor: float) -> bool:
    if abs(student - teacher) <= floor:
        return True
    if kind == LOWER:
        return student <= 1.1 * teacher
    if kind == SPREAD:
        return student >= 0.9 * teacher
    return abs(student - teacher) <= 0.1 * abs(teacher)


def gate(motion: dict, steering: dict, teacher: str, student: str) -> list[dict]:
    """One row per check: both figures, their ratio and whether the student passes."""
    t = {**_steer(steering[teacher]), **_motion(motion, teacher)}
    s = {**_steer(steering[student]), **_motion(motion, student)}
    rows = []
    for name, (kind, tv, floor) in t.items():
        sv = s[name][1]
        rows.append({"check": name, "teacher": round(tv, 4), "student": round(sv, 4),
                     "ratio": round(sv / tv, 3) if tv else None, "passes": _passes(kind, tv, sv, floor)})
    return rows


def markdown(rows: list[dict], teacher: str, student: str) -> str:
    lines = [f"| check | {teacher} | {student} | ratio | within 10 % |", "| --- | --- | --- | --- | --- |"]
    lines += [f"| {r['check']} | {r['teacher']:.3g} | {r['student']:.3g} | "
              f"{'' if r['ratio'] is None else format(r['ratio'], '.2f')} | {'yes' if r['passes'] else '**no**'} |"
              for r in rows]
    passed = sum(r["passes"] for r in rows)
    return "\n".join(lines) + f"\n\n{passed} of {len(rows)} checks pass.\n"
