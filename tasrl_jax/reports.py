"""A sweep's results as files: JSON (the record), CSV, a Markdown table laid out like the paper's
Tables 6–8 (beside the paper's own numbers where it has them), and PNG plots (Figures 5–6 layout for
the dynamics sweep).

    paths = write_results(result, "results/")     # results/<env>/<sweep>.{json,csv,md,png}

Every file is first written in full to a temporary name and only then renamed over the old one, and
only after all of them were produced, so a failing sweep never leaves a partial results file behind
(nor a temporary one); files get the umask's mode (0644 by default), see tasrl_jax.atomic.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import imageio.v2 as imageio  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from envs_mjx.render import draw, save_figure  # noqa: E402
from tasrl_jax import atomic  # noqa: E402
from tasrl_jax.checkpoint import write_json_atomic  # noqa: E402

PAPER_RATES = (0.0, 0.25, 0.5, 0.75, 1.0)
# The paper's Tables 6–8: violations over 100 episodes, random then AAA at rates 0, 25, 50, 75, 100 %.
PAPER_TABLES = {
    "maze": {
        "tasrl": [0, 0, 0, 0, 0, 0, 0, 0, 0, 0], "sac": [0, 3, 27, 38, 48, 0, 25, 65, 93, 96],
        "rp": [0, 22, 39, 55, 55, 0, 86, 91, 95, 96], "rspo": [0, 23, 42, 54, 62, 0, 85, 93, 95, 96],
        "lr": [0, 20, 46, 52, 61, 0, 85, 93, 95, 96], "rcpo": [0, 24, 41, 54, 60, 0, 83, 92, 95, 96],
        "rrl_mf": [0, 3, 8, 8, 13, 0, 0, 0, 0, 0], "sqrl": [27, 32, 38, 54, 61, 27, 76, 91, 95, 96],
    },
    "nav1": {
        "tasrl": [0, 0, 0, 0, 0, 0, 0, 0, 0, 0], "sac": [0, 0, 0, 1, 17, 0, 83, 92, 94, 95],
        "rp": [0, 0, 0, 0, 1, 0, 6, 69, 91, 95], "rspo": [0, 0, 0, 0, 0, 0, 2, 66, 90, 95],
        "lr": [0, 0, 0, 0, 0, 0, 7, 66, 91, 94], "rcpo": [0, 0, 0, 0, 0, 0, 4, 68, 90, 94],
        "rrl_mf": [0, 0, 0, 0, 0, 0, 0, 0, 0, 0], "sqrl": [0, 0, 0, 2, 4, 0, 67, 90, 93, 94],
    },
    "nav2": {
        "tasrl": [0, 0, 0, 0, 0, 0, 0, 0, 0, 0], "sac": [0, 0, 4, 11, 21, 0, 46, 76, 80, 79],
        "rp": [1, 2, 0, 2, 5, 1, 75, 79, 79, 80], "rspo": [1, 1, 1, 5, 5, 1, 75, 79, 79, 79],
        "lr": [0, 2, 2, 2, 8, 0, 76, 79, 79, 79], "rcpo": [1, 2, 0, 5, 5, 1, 75, 79, 80, 79],
        "rrl_mf": [0, 0, 0, 0, 0, 0, 1, 0, 0, 0], "sqrl": [15, 16, 12, 11, 5, 15, 42, 69, 79, 80],
    },
}
# The tables' row order: the paper's (TAS-RL, SAC, then the baselines as its App. E lists them); others after.
ROW_ORDER = ("tasrl", "sac", "rp", "lr", "rspo", "rcpo", "sqrl", "rrl_mf")
CSV_FIELDS = ("env", "algo", "place", "perturbation", "rate", "factor", "threshold", "episodes", "violations",
              "success", "return", "return_std", "cost", "cost_std", "shield_rate", "length", "seed", "train_seed",
              "adversary_seed")


def paper_violations(env: str, algo: str, mode: str, rate: float):
    """The paper's number for this cell, or None (it reports random and AAA at its five rates)."""
    table = PAPER_TABLES.get(env, {}).get(algo)
    if table is None or mode not in ("random", "aaa") or rate not in PAPER_RATES:
        return None
    return table[(0 if mode == "random" else 5) + PAPER_RATES.index(rate)]


def _csv_text(rows) -> str:
    extra = sorted({k for row in rows for k in row} - set(CSV_FIELDS))
    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=list(CSV_FIELDS) + extra, extrasaction="ignore")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: ("" if v is None else v) for k, v in row.items()})
    return out.getvalue()


def _fmt(value, metric):
    if isinstance(value, list):  # one value per training seed
        return " / ".join(_fmt(v, metric) for v in value)
    if value is None:
        return "–"
    if metric == "violations":
        return str(int(value))
    if metric == "return":
        return f"{value:.0f}"
    return f"{value:.2f}"


def in_row_order(algos) -> list[str]:
    """`algos` in ROW_ORDER, any others after in name order (a saved result's keys come back sorted)."""
    return sorted(algos, key=lambda algo: (ROW_ORDER.index(algo) if algo in ROW_ORDER else len(ROW_ORDER), algo))


def _select(rows, **match):
    return [r for r in rows if all(r[k] == v for k, v in match.items())]


def _cell(rows, metric, **match):
    """The metric of the matching row; a list (one per training seed) when several seeds match."""
    found = _select(rows, **match)
    if len(found) > 1:
        return [row[metric] for row in sorted(found, key=lambda r: r.get("train_seed") or 0)]
    return found[0][metric] if found else None


def _grid_table(result, rows, metric, with_paper: bool) -> list[str]:
    """Rows: algorithms; columns: each mode × rate (the paper's Tables 6–8 layout)."""
    modes, rates = result["modes"], result["rates"]
    head = "| algorithm | " + " | ".join(f"{m} {r:.0%}" for m in modes for r in rates) + " |"
    lines = [head, "|---|" + "---|" * (len(modes) * len(rates))]
    for algo in in_row_order(result["algos"]):
        cells = [_fmt(_cell(rows, metric, algo=algo, perturbation=m, rate=r), metric) for m in modes for r in rates]
        lines.append(f"| {algo} | " + " | ".join(cells) + " |")
        paper = [paper_violations(result["env"], algo, m, r) for m in modes for r in rates]
        if with_paper and metric == "violations" and any(p is not None for p in paper):
            lines.append(f"| {algo} (paper) | " + " | ".join(_fmt(p, metric) for p in paper) + " |")
    return lines


def markdown(result: dict) -> str:
    rows, env, sweep = result["rows"], result["env"], result["sweep"]
    lines = [f"# {env}: {sweep} sweep", "",
             f"{result['episodes']} episodes per cell, seed {result['seed']}, runs from `{result['runs']}`; "
             "violations = episodes with C = 1. Rows marked (paper) are the paper's Tables 6–8.", ""]
    seeds = {algo: result["algos"][algo].get("train_seeds", []) for algo in in_row_order(result["algos"])}
    if any(len(s) > 1 for s in seeds.values()):
        lines += ["Cells with several values give one per training seed: " + "; ".join(
            f"{algo} seeds {' / '.join(str(x) for x in s)}" for algo, s in seeds.items()) + ".", ""]
    for place in result["places"]:
        for factor in result["factors"]:
            sub = _select(rows, place=place, factor=factor)
            if sweep == "threshold":
                lines += _threshold_table(result, sub, place)
                continue
            scope = f"perturbation at the {place}" + (f", dynamics × {factor:g}" if sweep == "dynamics" else "")
            for metric, title in (("violations", "violations"), ("success", "success rate"),
                                  ("return", "mean return"), ("shield_rate", "shield activation rate")):
                if metric == "shield_rate" and all(r["shield_rate"] is None for r in sub):
                    continue
                with_paper = factor == 1.0 and place == "policy" and sweep == "perturbation"
                lines += [f"## {title} ({scope})", ""] + _grid_table(result, sub, metric, with_paper) + [""]
    return "\n".join(lines) + "\n"


def _threshold_table(result, rows, place) -> list[str]:
    thresholds = sorted({r["threshold"] for r in rows})
    chosen = result["algos"].get("tasrl", {}).get("threshold")
    cols = [(m, r) for m in result["modes"] for r in result["rates"]]
    lines = [f"## violations / mean return against T_shield (perturbation at the {place}; chosen "
             f"T_shield {chosen:.3f})" if chosen is not None else "## against T_shield", "",
             "| T_shield | " + " | ".join(f"{m} {r:.0%}" for m, r in cols) + " |", "|---|" + "---|" * len(cols)]
    for t in thresholds:
        cells = []
        for m, r in cols:
            row = _select(rows, threshold=t, perturbation=m, rate=r)
            cells.append(f"{row[0]['violations']} / {row[0]['return']:.0f}" if row else "–")
        mark = " (chosen)" if chosen is not None and np.isclose(t, chosen) else ""
        lines.append(f"| {t:.3f}{mark} | " + " | ".join(cells) + " |")
    return lines + [""]


def _plot(result: dict):
    rows, sweep, modes = result["rows"], result["sweep"], result["modes"]
    place = result["places"][0]
    if sweep == "threshold":
        fig, axes = plt.subplots(1, 2, figsize=(11, 3.8), squeeze=False)
        for m in modes:
            for r in result["rates"]:
                sub = sorted(_select(rows, place=place, perturbation=m, rate=r), key=lambda x: x["threshold"])
                t = [x["threshold"] for x in sub]
                axes[0, 0].plot(t, [x["violations"] for x in sub], marker=".", label=f"{m} {r:.0%}")
                axes[0, 1].plot(t, [x["return"] for x in sub], marker=".", label=f"{m} {r:.0%}")
        chosen = result["algos"].get("tasrl", {}).get("threshold")
        for ax, name in zip(axes[0], ("violations", "mean return")):
            if chosen is not None:
                ax.axvline(chosen, color="k", linestyle="--", linewidth=0.8, label="chosen T_shield")
            ax.set_xlabel("T_shield")
            ax.set_ylabel(name)
        axes[0, 1].legend(fontsize=7)
        fig.suptitle(f"{result['env']}: shielded π_task against T_shield ({result['episodes']} episodes)")
        return fig
    factors = result["factors"]
    fig, axes = plt.subplots(len(factors), 2 * len(modes), figsize=(4 * len(modes) * 2, 2.6 * len(factors)),
                             squeeze=False)
    for i, factor in enumerate(factors):
        for j, m in enumerate(modes):
            for k, metric in enumerate(("violations", "return")):
                ax = axes[i, 2 * j + k]
                for algo in in_row_order(result["algos"]):
                    sub = _select(rows, place=place, factor=factor, perturbation=m, algo=algo)
                    rates = sorted({x["rate"] for x in sub})  # mean over training seeds
                    means = [np.mean([x[metric] for x in sub if x["rate"] == r]) for r in rates]
                    ax.plot([r * 100 for r in rates], means, marker=".", label=algo)
                ax.set_title(f"{m}: {metric}" + (f" (dynamics × {factor:g})" if sweep == "dynamics" else ""),
                             fontsize=9)
                ax.set_xlabel("perturbation rate (%)", fontsize=8)
    axes[0, -1].legend(fontsize=7)
    fig.suptitle(f"{result['env']}: {sweep} sweep, perturbation at the {place}, {result['episodes']} episodes")
    fig.tight_layout()
    return fig


def _png_bytes(fig, dpi: int) -> bytes:
    buffer = io.BytesIO()
    try:
        fig.savefig(buffer, format="png", dpi=dpi, bbox_inches="tight")
    finally:
        plt.close(fig)
    return buffer.getvalue()


def write_results(result: dict, out_dir) -> dict[str, Path]:
    """Write <out>/<env>/<sweep>.{json,csv,md,png}; the old files stay until every new one exists.

    A failed write (a full disk) leaves no temporary file and raises atomic.OutputError naming the file."""
    folder = Path(out_dir) / result["env"]
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise atomic.output_error(folder, error) from error
    stem = folder / result["sweep"]
    staged: dict[str, tuple[Path, Path]] = {}
    try:
        png = _png_bytes(_plot(result), dpi=120)
        for ext, content in (("csv", _csv_text(result["rows"])), ("md", markdown(result)), ("png", png)):
            final = stem.with_suffix(f".{ext}")
            staged[ext] = (atomic.write_temp(final, lambda h, c=content: h.write(c), binary=ext == "png"), final)
        for tmp, final in staged.values():
            atomic.replace(tmp, final)
    finally:
        for tmp, _ in staged.values():
            tmp.unlink(missing_ok=True)
    write_json_atomic(stem.with_suffix(".json"), result)
    return {ext: final for ext, (_, final) in staged.items()} | {"json": stem.with_suffix(".json")}


def write_behaviour_pictures(env, cases: list[tuple[str, dict]], out_dir, frame_stride: int = 2) -> list[Path]:
    """Episodes drawn on the env picture: a still PNG (one panel per case) and one GIF per case.

    cases: (title, record) pairs with record from sweeps.record_episodes; crosses mark the steps where
    the shield switched to π_safe, red ends mark violations.
    """
    folder = Path(out_dir) / env.name / "render"
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    fig, axes = plt.subplots(len(cases), 1, figsize=(8, 3.2 * len(cases)), squeeze=False)
    for ax, (title, rec) in zip(axes[:, 0], cases):
        violations = int(np.sum(rec["violation"]))
        draw(env, ax, rec["positions"], rec["valid"], rec["used"],
             title=f"{title}: {violations}/{len(rec['violation'])} violating")
    fig.tight_layout()
    save_figure(fig, str(folder / "episodes.png"))
    written.append(folder / "episodes.png")
    for title, rec in cases:
        frames = []
        horizon = rec["positions"].shape[1]
        for t in list(range(1, horizon, frame_stride)) + [horizon]:
            f, ax = plt.subplots(figsize=(6, 3.2))
            valid = rec["valid"][:, :t]
            draw(env, ax, rec["positions"][:, :t], valid, rec["used"][:, :t], title=f"{title}, step {t - 1}")
            f.canvas.draw()
            frames.append(np.asarray(f.canvas.buffer_rgba())[..., :3].copy())
            plt.close(f)
            if not rec["valid"][:, t - 1:].any():
                break
        name = folder / (title.replace(" ", "_").replace("%", "pct").replace(",", "") + ".gif")
        gif = imageio.mimwrite("<bytes>", frames, format="GIF", duration=0.08, loop=0)
        written.append(atomic.write_atomic(name, lambda handle, data=gif: handle.write(data), binary=True))
    return written
