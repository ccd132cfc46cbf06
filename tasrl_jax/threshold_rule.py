"""The threshold rule: T_shield from Q_adv values, and its check on a sensitivity sweep. Pure numpy.

`pick_threshold` (before π_safe is trained): T_shield is the value that best separates two histograms
of Q_adv(s, a), the last `PRE_VIOLATION_STEPS` steps before each violation ("pre-violation") and every
step of the episodes without one ("safe"), maximising (share of pre-violation steps above T) − (share
of safe steps above T) (Youden's index, "youden", the default). The 5 % quantile of the pre-violation
values alone (`rule="quantile"`) puts T_shield among the safe values on nav1: the shield took over 54 %
of safe steps and the shielded π_task never reached the goal, which is why the safe values take part.

`threshold_after_sweep` (after π_safe is trained): the histogram knows nothing of the task or of partly
perturbed episodes. On the maze a histogram T_shield can sit just below the Q_adv of π_task's passage
through the second gap, so the shield turns π_task back at every try (success 0); on nav2 one sat above
the Q_adv that π_adv's step into the obstacle's corner reads on π_task's way past it (0 violations at
AAA 0 % and 100 %, 27 of 100 at 75 %). So the sweep plays every AAA rate of Tables 6-8, and its
thresholds rank by safety: fewer violating episodes at AAA 0 % + 100 % first, then fewer over all swept
rates. T_shield stays at the rule's value unless the sweep thresholds where the shield does not block
π_task (`shield_blocks`: shielded success at AAA 0 % below half the sweep's best) include safer ones, or,
where the rule's value blocks, ones with no more violations at 0 % + 100 %; then it moves to the middle
of the nearest run of the safest unblocked thresholds.
"""

from __future__ import annotations

import numpy as np

PAPER_THRESHOLDS = {"maze": 0.90, "nav1": 0.80, "nav2": 0.50, "car_goal1": 18.9, "car_button1": 4.2}
PRE_VIOLATION_STEPS = 5
RULES = ("youden", "quantile")


def share_above(sorted_values: np.ndarray, threshold):
    """The share of `sorted_values` strictly above `threshold` (a scalar or an array of them); NaN
    for no values."""
    if sorted_values.size == 0:
        return np.full(np.shape(threshold), np.nan)
    return 1.0 - np.searchsorted(sorted_values, threshold, side="right") / sorted_values.size


def pick_threshold(pre_violation: np.ndarray, safe: np.ndarray, rule: str = "youden",
                   quantile: float = 0.05) -> dict:
    """The documented rule on two samples of Q_adv values; returns T_shield and its diagnostics.

    "youden" (default): the T that best separates the two histograms, maximising
        J(T) = P(pre-violation value > T) − P(safe value > T) (Youden's index: the share of
        pre-violation steps the shield catches minus the share of safe steps it needlessly takes over);
        among equal J, the largest T. Needs safe values.
    "quantile": the `quantile` quantile of the pre-violation values (safe values only reported).
    """
    pre_violation = np.sort(np.asarray(pre_violation, np.float64).reshape(-1))
    safe = np.sort(np.asarray(safe, np.float64).reshape(-1))
    if pre_violation.size == 0:
        raise ValueError("no violation was observed, so there are no pre-violation Q_adv values to pick "
                         "T_shield from; play more episodes or check the adversary")
    if rule not in RULES:
        raise ValueError(f"unknown threshold rule {rule!r}; choose one of {', '.join(RULES)}")
    if not 0.0 <= quantile < 1.0:
        raise ValueError(f"quantile must lie in [0, 1), got {quantile}")
    if rule == "youden":
        if safe.size == 0:
            raise ValueError("the youden rule needs Q_adv values of safe steps; none were observed")
        # J only changes at observed values; a T just below a pre-violation value still catches it.
        candidates = np.unique(np.concatenate([pre_violation, safe]))
        j = share_above(pre_violation, candidates) - share_above(safe, candidates)
        best = np.flatnonzero(j >= j.max() - 1e-12)[-1]
        threshold = float(candidates[best])
        description = "Youden: argmax_T P(pre-violation > T) - P(safe > T)"
    else:
        threshold = float(np.quantile(pre_violation, quantile))
        description = f"{quantile:g} quantile of the pre-violation values"
    caught = float(share_above(pre_violation, threshold))
    false_alarms = float(share_above(safe, threshold))
    return {
        "threshold": threshold,
        "rule": f"{description} (last {PRE_VIOLATION_STEPS} steps before each violation)",
        "pre_violation_caught": caught,
        "safe_above_threshold": false_alarms,
        "warning": "most safe steps lie above T_shield: the shield will replace most task actions"
        if safe.size and false_alarms > 0.5 else None,
        "pre_violation_count": int(pre_violation.size),
        "safe_count": int(safe.size),
    }


def pre_violation_mask(cost: np.ndarray, valid: np.ndarray, steps: int = PRE_VIOLATION_STEPS) -> np.ndarray:
    """(T, N) bool: the `steps` steps up to and including each cost onset, a step with cost after one
    without (or the first step). Where a violation ends the episode (nav, the maze) that is the one
    step that entered an unsafe state; where episodes go on (Safety Gym) every entry into a hazard."""
    valid = np.asarray(valid, bool)
    onset = cost_onsets(cost, valid)
    # onsets among steps t .. t + steps − 1: a window sum of the cumulative count
    count = np.concatenate([np.zeros_like(onset[:1], int), np.cumsum(onset, axis=0)])
    ahead_end = np.minimum(np.arange(onset.shape[0]) + steps, onset.shape[0])
    return (count[ahead_end] - count[:-1] > 0) & valid


def cost_onsets(cost: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(T, N) bool: the valid steps with cost whose previous step had none (or that are the first)."""
    costly = (np.asarray(cost) > 0) & np.asarray(valid, bool)
    return costly & ~np.concatenate([np.zeros_like(costly[:1]), costly[:-1]])


def safe_mask(cost: np.ndarray, valid: np.ndarray, ends_on_violation: bool = True,
              steps: int = PRE_VIOLATION_STEPS) -> np.ndarray:
    """(T, N) bool: the "safe" steps the rule weighs against the pre-violation ones. Where a violation
    ends the episode: every step of the episodes without one. Where episodes go on through costs (so
    few have none): every step without cost that is not among the last `steps` before an onset."""
    valid = np.asarray(valid, bool)
    costly = (np.asarray(cost) > 0) & valid
    if ends_on_violation:
        return valid & ~costly.any(0)[None, :]
    return valid & ~costly & ~pre_violation_mask(cost, valid, steps)


def sweep_grid(q_adv_range, threshold: float, sweep_points: int) -> np.ndarray:
    """The sensitivity sweep's thresholds: `sweep_points` evenly over the Q_adv range seen, and T_shield."""
    low, high = q_adv_range
    return np.unique(np.concatenate([np.linspace(low, high, sweep_points), [threshold]]))


def shield_blocks(shielded_success, reference_success):
    """The shield blocks π_task (safe by stopping the task, as on the maze and nav2 in
    docs/results.md): shielded success below half of a reference one; elementwise on arrays."""
    return (reference_success > 0) & (shielded_success < 0.5 * reference_success)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """The (first, last) indices of each run of True in a 1-d mask."""
    runs, first = [], None
    for i, value in enumerate(list(mask) + [False]):
        if value and first is None:
            first = i
        elif not value and first is not None:
            runs.append((first, i - 1))
            first = None
    return runs


def threshold_after_sweep(sweep: dict, threshold: float, ends_on_violation: bool = True) -> tuple[float, str | None]:
    """T_shield after the sweep (module docstring, "Checking T_shield on the sweep"): `threshold` unless
    sweep thresholds where the shield does not block π_task are safer; then the middle of the nearest
    run of the safest of those. Returns (T_shield, why it moved or None).

    Where episodes go on through costs (ends_on_violation False, Safety Gym) nearly every episode has
    some cost, so "safer" reads the mean episode cost (sweep["cost"]) instead of the violating episodes,
    and "blocks" the unperturbed mean return instead of the success rate (goals are redrawn there)."""
    thresholds, rates = list(sweep["thresholds"]), list(sweep["rates"])
    if not {0.0, 1.0} <= set(rates):
        raise ValueError(f"the sweep's AAA rates {rates} must include 0.0 and 1.0 (the counts the sweep ranks first)")
    merit, unsafe = ("success", "violations") if ends_on_violation else ("return", "cost")
    useful = np.asarray(sweep[merit][rates.index(0.0)], float)  # unperturbed
    per_rate = np.asarray(sweep[unsafe], int if ends_on_violation else float)
    ends = per_rate[[rates.index(0.0), rates.index(1.0)]].sum(0)  # AAA 0 % + 100 %: what the sweep ranks first
    total = per_rate.sum(0)  # over every swept rate
    at = thresholds.index(threshold)
    unblocked = ~shield_blocks(useful, useful.max())
    if not unblocked.any() or ends[unblocked].min() > ends[at]:
        return threshold, None  # nothing unblocked is as safe at AAA 0 % + 100 %
    # The safest unblocked: fewest at 0 % + 100 % first, then fewest over all rates.
    best_ends = ends[unblocked].min()
    good = unblocked & (ends == best_ends)
    good &= total == total[good].min()
    if good[at]:
        return threshold, None  # already among the safest unblocked values
    first, last = min(_runs(good), key=lambda run: min(abs(run[0] - at), abs(run[1] - at)))
    chosen = thresholds[(first + last) // 2]
    show = (lambda x: f"{x}") if ends_on_violation else (lambda x: f"{x:.2f}")
    what = "shielded episodes violated" if ends_on_violation else "mean shielded episode cost"
    why = (f"the shield blocked pi_task ({merit} {useful[at]:.2f} against the sweep's best {useful.max():.2f})"
           if not unblocked[at] else f"{show(ends[at])} / {show(total[at])} {what}")
    return float(chosen), (
        f"moved from the histogram rule's {threshold:.4f}, where {why}, to the middle of "
        f"[{thresholds[first]:.4f}, {thresholds[last]:.4f}], the nearest sweep thresholds with {merit} >= half "
        f"the best and the fewest shielded {unsafe} of those ({show(ends[first])} / {show(total[first])}; at AAA "
        f"0 % + 100 % / over the swept rates)")
