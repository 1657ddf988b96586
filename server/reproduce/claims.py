"""What the paper reports, and whether the twin's results agree with it.

The published numbers (Xia et al., Sec. IV) live here and only here; every check reads
the twin's side from a results object (experiments.aggregate), so nothing the twin
produces is hard-coded. A check is a relation the paper claims (an ordering, a trend or
a threshold from the issue's "done when"), not a match of the paper's exact numbers:
the twin is a model with assumed constants and can only be expected to reproduce the
ordering and rough size.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

# Fig. 4 (phantom, master-slave): "151 mN vs 427 mN" over steps 1-41; after the eye
# rotation the fixed RCM rises to about 1200 mN, the adjusted one stays about 430 mN;
# at the end of the rotation (step 47) the adjusted force is back below 200 mN.
PAPER_FIG4 = {
    "peak_before_rotation_mN": {"fixed": 427.0, "adaptive": 151.0},
    "peak_after_rotation_mN": {"fixed": 1200.0, "adaptive": 430.0},
    "force_at_rotation_end_below_mN": 200.0,
}
# Table I (ex-vivo porcine eye, l_r = 3, beta = 100 mN, C = 100 %), one test each.
PAPER_TABLE1 = {
    "adaptive": {"force_reduction_pct": 64.2, "angle_range_pct": 134.0},
    "airs": {"force_reduction_pct": 73.7, "angle_range_pct": 26.2},
}
# Fig. 7(a)'s text gives another figure for the same comparison (one test).
PAPER_FIG7_ADAPTIVE_REDUCTION_PCT = 49.0

# The stated master rotation rate of Fig. 4-5 and the sweep rate of Fig. 6-7, rad/s.
PAPER_MASTER_RATE_RAD_S = 0.005
PAPER_SWEEP_RATE_RAD_S = 0.0085

# The acceptance thresholds for Table I.
ADAPTIVE_MIN_REDUCTION_PCT = 40.0
AIRS_MAX_ANGLE_RANGE_PCT = 50.0
ADAPTIVE_MIN_ANGLE_RANGE_PCT = 90.0


def paper_values() -> dict[str, Any]:
    """The paper's numbers, as stored in results.json beside the twin's."""
    return {"fig4": PAPER_FIG4, "table1": PAPER_TABLE1,
            "fig7_adaptive_force_reduction_pct": PAPER_FIG7_ADAPTIVE_REDUCTION_PCT}


def _claim(claim_id: str, source: str, text: str, holds: bool, twin: str, paper: str,
           margin: float) -> dict[str, Any]:
    """One checked claim. margin: how far the twin is on the right side of the relation
    (negative when it fails), in the unit the twin string uses."""
    return {"id": claim_id, "source": source, "claim": text, "holds": bool(holds),
            "twin": twin, "paper": paper, "margin": float(margin)}


def monotone_within_spread(points: Sequence[tuple[float, float, float]]
                           ) -> tuple[bool, float, int]:
    """Does a quantity fall along `points`, within the repeat spread?

    points: (mean, min, max) over repeats, ordered in the direction the quantity should
    fall. A rise of the mean from one point to the next is tolerated when the two
    points' repeat ranges overlap (the next minimum is not above the previous maximum);
    the last mean must also be below the first. Returns (holds, margin, index): margin is
    the smallest slack over the steps (the previous maximum minus the next minimum for a
    rise, in the quantity's unit; negative when a rise leaves the spread) and index the
    step (1..n-1) where it occurs, or first mean - last mean and index 0 when that is
    smaller.
    """
    slacks = [(points[index - 1][2] - points[index][1], index)
              for index in range(1, len(points)) if points[index][0] > points[index - 1][0]]
    overall = points[0][0] - points[-1][0]
    margin, index = min([*slacks, (overall, 0)])
    holds = all(slack >= 0 for slack, _ in slacks) and overall > 0
    return holds, margin, index


_GRID_NAMES = {"l_r": ("l_r", ""), "beta_mN": ("β", " mN")}


def _fig6_trend(rows: Sequence[dict[str, Any]], along: str, fixed: str,
                descending: bool) -> tuple[bool, float, str]:
    """Check the Fig. 6 trend along `along` at every value of `fixed`; the text names
    the tightest (or failing) place."""
    along_name, along_unit = _GRID_NAMES[along]
    fixed_name, fixed_unit = _GRID_NAMES[fixed]
    worst_margin, worst_text, holds = float("inf"), "", True
    for fixed_value in sorted({r[fixed] for r in rows}):
        line = sorted((r for r in rows if r[fixed] == fixed_value), key=lambda r: r[along],
                      reverse=descending)
        points = [(r["mean_force_mN"], r["min_force_mN"], r["max_force_mN"]) for r in line]
        ok, margin, index = monotone_within_spread(points)
        holds = holds and ok
        if margin >= worst_margin:
            continue
        worst_margin = margin
        start, end = (0, len(line) - 1) if index == 0 else (index - 1, index)
        change = points[end][0] - points[start][0]
        worst_text = (f"at {fixed_name} = {fixed_value:g}{fixed_unit}, {along_name} "
                      f"{line[start][along]:g} -> {line[end][along]:g}{along_unit} changes "
                      f"the mean force by {change:+.1f} mN")
        if index != 0:
            worst_text += f" (repeat ranges {'overlap' if margin >= 0 else 'apart'} by " \
                          f"{abs(margin):.1f} mN)"
    return holds, worst_margin, worst_text


def evaluate_claims(results: dict[str, Any]) -> list[dict[str, Any]]:
    """Check the paper's claims against a results object; one dict per claim."""
    claims: list[dict[str, Any]] = []
    rows = {r["strategy"]: r for r in results["table1"]}
    adaptive, airs = rows["adaptive"], rows["airs"]

    def pct(row: dict[str, Any], key: str) -> str:
        return f"{row[key]:.1f} %"

    claims.append(_claim(
        "table1-airs-reduces-more", "Table I",
        "AIRS reduces the force more than online adjusting",
        airs["force_reduction_pct"] > adaptive["force_reduction_pct"],
        f"AIRS {pct(airs, 'force_reduction_pct')} vs adaptive "
        f"{pct(adaptive, 'force_reduction_pct')}",
        "73.7 % vs 64.2 %",
        airs["force_reduction_pct"] - adaptive["force_reduction_pct"]))
    claims.append(_claim(
        "table1-adaptive-reduction", "Table I",
        f"online adjusting reduces the force by more than {ADAPTIVE_MIN_REDUCTION_PCT:g} %",
        adaptive["force_reduction_pct"] > ADAPTIVE_MIN_REDUCTION_PCT,
        pct(adaptive, "force_reduction_pct"), "64.2 % (49 % in the text of Fig. 7(a))",
        adaptive["force_reduction_pct"] - ADAPTIVE_MIN_REDUCTION_PCT))
    claims.append(_claim(
        "table1-airs-angle-range", "Table I",
        f"AIRS keeps less than {AIRS_MAX_ANGLE_RANGE_PCT:g} % of the fixed angle range",
        airs["angle_range_pct"] < AIRS_MAX_ANGLE_RANGE_PCT,
        pct(airs, "angle_range_pct"), "26.2 %",
        AIRS_MAX_ANGLE_RANGE_PCT - airs["angle_range_pct"]))
    claims.append(_claim(
        "table1-adaptive-angle-range", "Table I",
        f"online adjusting keeps at least {ADAPTIVE_MIN_ANGLE_RANGE_PCT:g} % of the fixed "
        "angle range",
        adaptive["angle_range_pct"] >= ADAPTIVE_MIN_ANGLE_RANGE_PCT,
        pct(adaptive, "angle_range_pct"), "134 %",
        adaptive["angle_range_pct"] - ADAPTIVE_MIN_ANGLE_RANGE_PCT))
    claims.append(_claim(
        "table1-airs-keeps-less-range", "Table I",
        "AIRS keeps less angle range than online adjusting",
        airs["angle_range_pct"] < adaptive["angle_range_pct"],
        f"AIRS {pct(airs, 'angle_range_pct')} vs adaptive {pct(adaptive, 'angle_range_pct')}",
        "26.2 % vs 134 %", adaptive["angle_range_pct"] - airs["angle_range_pct"]))
    steps = {label: block["steps"]["mean"]
             for label, block in results["fig7"]["strategies"].items()}
    fewest_others = min(steps["fixed"], steps["adaptive"])
    claims.append(_claim(
        "fig7-airs-fewest-steps", "Fig. 7(b)",
        "AIRS finishes the sweep in the fewest steps",
        steps["airs"] < fewest_others,
        f"AIRS {steps['airs']:.0f}, adaptive {steps['adaptive']:.0f}, "
        f"fixed {steps['fixed']:.0f} steps", "fewest steps for AIRS (no number given)",
        fewest_others - steps["airs"]))

    lr_ok, lr_margin, lr_text = _fig6_trend(results["fig6"], "l_r", "beta_mN",
                                            descending=False)
    claims.append(_claim(
        "fig6-force-falls-with-lr", "Fig. 6",
        "at each beta, the mean force falls as l_r rises (within the repeat spread)",
        lr_ok, lr_text, "enlarging l_r reduces the force",
        lr_margin))
    beta_ok, beta_margin, beta_text = _fig6_trend(results["fig6"], "beta_mN", "l_r",
                                                  descending=True)
    claims.append(_claim(
        "fig6-force-falls-as-beta-falls", "Fig. 6",
        "at each l_r, the mean force falls as beta falls (within the repeat spread)",
        beta_ok, beta_text,
        "decreasing beta reduces the force (little between 50 and 0 mN)", beta_margin))

    summary = results["fig4"]["summary"]
    for key, label, paper in (("peak_before_rotation_mN", "before the eye rotation",
                               "151 vs 427 mN"),
                              ("peak_after_rotation_mN", "after the eye rotation",
                               "about 430 vs 1200 mN")):
        fixed_value = summary["fixed"][key]["mean"]
        adaptive_value = summary["adaptive"][key]["mean"]
        claims.append(_claim(
            f"fig4-{key.removesuffix('_mN').replace('_', '-')}", "Fig. 4",
            f"online adjusting keeps the peak force {label} below the fixed RCM's",
            adaptive_value < fixed_value,
            f"{adaptive_value:.0f} vs {fixed_value:.0f} mN", paper,
            fixed_value - adaptive_value))
    at_end = summary["adaptive"]["force_at_rotation_end_mN"]["mean"]
    limit = PAPER_FIG4["force_at_rotation_end_below_mN"]
    claims.append(_claim(
        "fig4-recovers-after-rotation", "Fig. 4(a)",
        f"online adjusting is back below {limit:g} mN when the eye rotation ends (step "
        f"{results['fig4']['eye_rotation']['last_step'] + 1})",
        at_end < limit, f"{at_end:.0f} mN", f"below {limit:g} mN", limit - at_end))
    return claims
