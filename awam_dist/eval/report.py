"""The policy benchmark's report: one row per policy and baseline (open-loop MSE, afd peak error, closed-loop
success with its 95% Wilson interval, closest approach), the paired tests of the full model against every other
policy on the same episodes, the table printed at the end, and the picture (PNG); also the closed-loop
evaluator's table."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from awam_dist.eval.baselines import RIDGES
from awam_dist.eval.benchmark_runs import (HUMAN_TABLE, VARIANTS, held_out_split, last_step, source_commit,
                                           training_threads)
from awam_dist.eval.metaworld_loop import OVERFIT_SPLIT
from awam_dist.eval.metrics import (episode_of, mcnemar_exact, paired_by_key, paired_outcomes, success_interval,
                                    wilcoxon_paired)

ALPHA = 0.05  # a comparison is reported as a difference only below this p
OVERFIT_TARGET = 0.9  # the overfit check: the trained policy solves this share of the expert's training episodes


def rate(row: dict) -> float:
    return float(row["rate"])


def interval(row: dict) -> list[float] | None:
    """The 95% Wilson interval of a closed-loop row's rate (from its counts: also for rows written before the
    interval was stored)."""
    return success_interval(row["successes"], row["episodes"]) if "successes" in row else None


def policy_runs(episodes: list[dict]) -> list[dict]:
    """The policy's episodes of a closed-loop report (beside the scripted expert's; a ridge policy's carry no
    ``who``)."""
    return [e for e in episodes if e.get("who", "policy") == "policy"]


def closed_loop_episodes(cl: dict, name: str) -> list[dict] | None:
    """A policy's closed-loop episodes: a variant's and the scripted expert's from the variants' evaluations
    (``who``), a ridge policy's from its own; None where they were not kept."""
    if name == "scripted":
        source = next((cl[v] for v in VARIANTS if v in cl), {})
        return [e for e in source.get("episodes", []) if e.get("who") == "scripted"] or None
    episodes = cl.get(name, {}).get("episodes")
    if episodes is None:
        return None
    return policy_runs(episodes)


def paired_tests(cl: dict, first: str = "full") -> dict:
    """The exact McNemar test of ``first`` against every other policy with kept episodes, on the same episodes."""
    mine = closed_loop_episodes(cl, first)
    if mine is None:
        return {}
    out = {}
    for other in [*VARIANTS, *RIDGES, "scripted"]:
        theirs = closed_loop_episodes(cl, other) if other != first else None
        if theirs is not None:
            out[other] = mcnemar_exact(*paired_outcomes(mine, theirs))
    return out


HUMAN_TABLE_NAMES = {"full": "Full", "no_human": "w/o Human", "no_human_no_affordance": "w/o Human & Afd",
                     "no_affordance": "w/o Afd"}  # the paper's row names
# the open-loop panel's short labels (eight predictors side by side)
SHORT_NAMES = {**HUMAN_TABLE_NAMES, "ridge": "ridge", "ridge_latents": "ridge+lat", "task_mean": "task mean",
               "zero": "zeros"}
PER_ITEM = ("val_episode_mse", "afd_episode_errors_px")  # the open loop's errors per episode: tests, not report


def open_loop_tests(ol: dict, first: str = "full") -> dict:
    """The Wilcoxon signed-rank test of ``first`` against every other predictor on the same held-out episodes: the
    action MSE of each episode's clips and, against the per-task mean field, the afd peak error of its frames. The
    episode is the unit because its clips overlap in time. Empty where the open loops kept no per-episode errors
    (rows written before they were)."""
    mine = ol.get(first, {})
    out = {"val_mse": {}, "afd_peak_error": {}}
    for other in [*VARIANTS, *RIDGES, "task_mean", "zero"]:
        theirs = ol.get(other, {})
        if other != first and "val_episode_mse" in mine and "val_episode_mse" in theirs:
            out["val_mse"][other] = wilcoxon_paired(*paired_by_key(mine["val_episode_mse"],
                                                                   theirs["val_episode_mse"]))
    fields = ol.get("task_mean", {}).get("afd_episode_errors_px")
    if mine.get("afd_episode_errors_px") and fields:
        out["afd_peak_error"]["task_mean"] = wilcoxon_paired(*paired_by_key(mine["afd_episode_errors_px"], fields))
    return out


def error_verdict(first: str, other: str, what: str, test: dict) -> str:
    """As :func:`verdict`, for a lower error on the same held-out episodes (Wilcoxon signed-rank)."""
    counts = (f"Wilcoxon p = {test['p']:.3g}; {first} lower on {test['a_lower']}, {other} on {test['b_lower']}, "
              f"median difference {test['median_difference']:+.3g}")
    if test["p"] >= ALPHA or test["lower"] is None:
        return f"{first} and {other} are not distinguishable in {what} at n = {test['n']} episodes ({counts})"
    winner, loser = (first, other) if test["lower"] == "a" else (other, first)
    return f"{winner} has a lower {what} than {loser} at n = {test['n']} episodes ({counts})"


def verdict(first: str, other: str, test: dict) -> str:
    """The words a comparison may use: a difference only at p < ALPHA, otherwise that the two cannot be told
    apart at this n."""
    if test["p"] >= ALPHA:
        return (f"{first} and {other} are not distinguishable at n = {test['n']} (exact McNemar p = {test['p']:.3g}; "
                f"{test['a_only']} episodes only {first} solved, {test['b_only']} only {other})")
    winner, loser = (first, other) if test["a_only"] > test["b_only"] else (other, first)
    return (f"{winner} beats {loser} at n = {test['n']} (exact McNemar p = {test['p']:.3g}; {test['a_only']} "
            f"episodes only {first} solved, {test['b_only']} only {other})")


def closest(row: dict) -> float | None:
    """The mean closest approach (cm) of a closed-loop row (None in an eval.json from before it was measured)."""
    return row.get("closest_cm")


def trained_updates(args: argparse.Namespace) -> dict:
    """Each variant's Stage I and Stage II update counts, read from its runs' metrics (a lever study changes them,
    and the checkpoints scored are the record); empty where the report has no run directory."""
    out = getattr(args, "out", None)
    if out is None:
        return {}
    return {v: {stage: last_step(out / v / stage) for stage in ("stage1", "stage2")} for v in args.variants}


def make_report(args: argparse.Namespace, ol: dict, cl: dict, seconds: float) -> dict:
    report = {}
    for variant in args.variants:
        row = {"val_mse": ol[variant]["val"], "train_mse": ol[variant]["train"],
               "success": rate(cl[variant]["overall"]["policy"]),
               "success_ci": interval(cl[variant]["overall"]["policy"]),
               "tasks": {t: rate(r["policy"]) for t, r in cl[variant]["tasks"].items()},
               "closest_cm": closest(cl[variant]["overall"]["policy"]),
               "tasks_closest_cm": {t: closest(r["policy"]) for t, r in cl[variant]["tasks"].items()}}
        row.update({k: v for k, v in ol[variant].items()
                    if (k.startswith("afd_") or k == "codec_peak_error_px") and v is not None and k not in PER_ITEM})
        report[variant] = row
    scripted = cl[args.variants[0]]  # every eval_metaworld run scores the scripted expert on the same episodes
    report.update({
        **{name: {"val_mse": ol[name]["val"], "train_mse": ol[name]["train"], "lambda": ol[name].get("lambda"),
                  "success": rate(cl[name]["overall"]), "success_ci": interval(cl[name]["overall"]),
                  "tasks": {t: rate(r) for t, r in cl[name]["tasks"].items()},
                  "closest_cm": closest(cl[name]["overall"]),
                  "tasks_closest_cm": {t: closest(r) for t, r in cl[name]["tasks"].items()}}
           for name in RIDGES},
        "task_mean": {"val_mse": ol["task_mean"]["val"], "train_mse": ol["task_mean"]["train"],
                      **{k: v for k, v in ol["task_mean"].items() if k.startswith("afd_") and k not in PER_ITEM}},
        "zero": {"val_mse": ol["zero"]["val"], "train_mse": ol["zero"]["train"]},
        "scripted": {"success": rate(scripted["overall"]["scripted"]),
                     "success_ci": interval(scripted["overall"]["scripted"]),
                     "tasks": {t: rate(r["scripted"]) for t, r in scripted["tasks"].items()},
                     "closest_cm": closest(scripted["overall"]["scripted"]),
                     "tasks_closest_cm": {t: closest(r["scripted"]) for t, r in scripted["tasks"].items()}},
        "paired": paired_tests(cl), "open_loop_paired": open_loop_tests(ol), "task_list": list(args.tasks),
        "seconds": round(seconds, 1), "commit": getattr(args, "commit", None) or source_commit(),
        "settings": {"preset": args.preset, "episodes": args.episodes, "val_episodes": args.val_episodes,
                     "frames": args.frames, "clips_per_episode": args.clips_per_episode,
                     "eval_episodes": args.eval_episodes, "eval_seed": args.eval_seed, "split": args.split,
                     "first_episode": args.first_episode,
                     "execute": args.execute, "max_frames": args.max_frames, "sampler": scripted.get("sampler"),
                     "training_seeds": [args.seed],
                     "variants": list(args.variants), "training_threads": training_threads(args),
                     "human_only_tasks": list(getattr(args, "human_only_tasks", [])),
                     "human_only_episodes": getattr(args, "human_only_episodes", 0),
                     "frame_encoder": getattr(args, "frame_encoder", None) or "none",
                     "updates": trained_updates(args),
                     "overrides": args.overrides,
                     "clips": {k: len(v) for k, v in ol.get("clips", {}).items()}},
    })
    held = ol.get("clips", {}).get("val", [])
    report["held_out"] = {"split": held_out_split(args), "clips": len(held),
                          "episodes": len({episode_of(s) for s in held})}
    if set(HUMAN_TABLE) <= set(args.variants):
        report["human_table"] = human_table(args, cl)
    if args.split == OVERFIT_SPLIT:  # the overfit check: the training placements replayed
        mine, expert = cl["full"]["overall"]["policy"]["successes"], scripted["overall"]["scripted"]["successes"]
        report["overfit"] = {"full": mine, "scripted": expert, "episodes": cl["full"]["overall"]["policy"]["episodes"],
                             "ratio": mine / expert if expert else None, "target": OVERFIT_TARGET}
    return report


def kind_counts(task_rows: dict, tasks: list[str]) -> dict | None:
    """Successes over ``tasks`` of a variant's per-task closed-loop rows, with the rate and its Wilson interval."""
    rows = [task_rows[t]["policy"] for t in tasks if t in task_rows]
    if not rows:
        return None
    wins, n = sum(r["successes"] for r in rows), sum(r["episodes"] for r in rows)
    return {"successes": wins, "episodes": n, "rate": wins / n if n else None, "ci": success_interval(wins, n)}


def kind_test(cl: dict, other: str, tasks: list[str]) -> dict | None:
    """The exact McNemar test of the full model against ``other`` on their episodes of ``tasks``; None where either
    kept no episodes or there is no such task."""
    mine, theirs = closed_loop_episodes(cl, "full"), closed_loop_episodes(cl, other)
    if mine is None or theirs is None or not tasks:
        return None
    return mcnemar_exact(*paired_outcomes(*([e for e in eps if e["task"] in tasks] for eps in (mine, theirs))))


def human_table(args: argparse.Namespace, cl: dict) -> dict:
    """The paper's human x affordance table at this scale: the four variants of HUMAN_TABLE in the paper's order,
    success over every task, over the tasks robot clips cover and over those only human clips cover, and for every
    row but Full the paired test against Full on each of those (``against_full``; no correction for their number)."""
    human_only = [t for t in args.tasks if t in getattr(args, "human_only_tasks", [])]
    robot = [t for t in args.tasks if t not in human_only]
    kinds = {"all": list(args.tasks), "robot_tasks": robot, "human_only_tasks": human_only}
    rows = []
    for variant in HUMAN_TABLE:
        tasks = cl[variant]["tasks"]
        rows.append({"variant": variant, "human": "no_human" not in variant,
                     "affordance": "no_affordance" not in variant,
                     **{kind: kind_counts(tasks, names) for kind, names in kinds.items()},
                     "against_full": None if variant == "full" else
                     {kind: kind_test(cl, variant, names) for kind, names in kinds.items()}})
    return {"rows": rows, "robot_tasks": robot, "human_only_tasks": human_only,
            "human_only_episodes": getattr(args, "human_only_episodes", 0)}


def human_table_lines(table: dict) -> list[str]:
    def cell(c):
        if c is None:
            return "-"
        return f"{c['successes']}/{c['episodes']} ({c['rate']:.2f} [{c['ci'][0]:.2f}, {c['ci'][1]:.2f}])"

    lines = [f"human x affordance (paper's Q2 table; robot-covered tasks: {', '.join(table['robot_tasks'])}; "
             f"only human clips cover: {', '.join(table['human_only_tasks']) or 'none'})",
             "| | human | afd | all tasks | robot-covered tasks | human-only tasks | McNemar p against Full (all / "
             "robot-covered / human-only) |", "|---|---|---|---|---|---|---|"]
    for row in table["rows"]:
        tests = row.get("against_full") or {}
        against = " / ".join("-" if tests.get(kind) is None else f"{tests[kind]['p']:.2g}"
                             for kind in ("all", "robot_tasks", "human_only_tasks"))
        lines.append(f"| {HUMAN_TABLE_NAMES[row['variant']]} | {'yes' if row['human'] else 'no'} | "
                     f"{'yes' if row['affordance'] else 'no'} | {cell(row['all'])} | {cell(row['robot_tasks'])} | "
                     f"{cell(row['human_only_tasks'])} | {against if tests else ''} |")
    return lines


def overfit_line(check: dict) -> str:
    ratio = "-" if check["ratio"] is None else f"{check['ratio']:.0%}"
    reached = check["ratio"] is not None and check["ratio"] >= check["target"]
    return (f"overfit check (training placements replayed): full solved {check['full']} of {check['episodes']} "
            f"episodes, the scripted expert {check['scripted']}: {ratio} of the expert's successes, target "
            f"{check['target']:.0%}: {'reached' if reached else 'NOT reached (a defect in the training path?)'}")


def table(report: dict) -> str:
    def f(v, fmt="{:.3f}"):
        return "-" if v is None else fmt.format(v)

    def afd(r):
        median = r.get("afd_peak_error_median_px")
        return f(r.get("afd_peak_error_px"), "{:.2f}") + ("" if median is None else f" (median {median:.1f})")

    tasks = report["task_list"]
    head = ["", "train MSE", "held-out MSE", "afd peak err (px): mean (median)", "success [95% CI]", *tasks,
            "closest (cm)"]
    rows = []
    for name in (*[v for v in VARIANTS if v in report], *[r for r in RIDGES if r in report], "task_mean", "zero",
                 "scripted"):
        r = report[name]
        ci = r.get("success_ci")
        rows.append([name, f(r.get("train_mse")), f(r.get("val_mse")), afd(r),
                     f(r.get("success"), "{:.2f}") + ("" if ci is None else f" [{ci[0]:.2f}, {ci[1]:.2f}]"),
                     *[f(r.get("tasks", {}).get(t), "{:.2f}") for t in tasks],
                     f(r.get("closest_cm"), "{:.1f}")])
    widths = [max(len(str(row[i])) for row in [head, *rows]) for i in range(len(head))]
    lines = ["| " + " | ".join(str(c).ljust(w) for c, w in zip(head, widths)) + " |",
             "|" + "|".join("-" * (w + 2) for w in widths) + "|"]
    lines += ["| " + " | ".join(str(c).ljust(w) for c, w in zip(row, widths)) + " |" for row in rows]
    held = report.get("held_out")
    if held and held["clips"]:
        lines.append(f"held-out (open loop): {held['clips']} clips of {held['episodes']} episodes of the "
                     f"{held['split']} placement split" + (" (sealed: no setting or checkpoint was chosen on them)"
                                                           if held["split"] == "test" else
                                                           " (they also chose Stage I's checkpoints)"))
    codec = report.get("full", {}).get("codec_peak_error_px")
    if codec is not None:
        lines.append(f"afd codec's own reconstruction of the held-out fields: {codec:.2f} px (the floor for the "
                     "predicted World's afd)")
    by_task = report.get("full", {}).get("afd_peak_error_tasks_px")
    if by_task:
        mean_field = report["task_mean"].get("afd_peak_error_tasks_px", {})
        frames = report["full"].get("afd_frames_tasks", {})
        lines.append("afd peak error by task (px), full / per-task mean field (held-out frames with a field): " +
                     ", ".join(f"{t} {f(by_task.get(t), '{:.1f}')} / {f(mean_field.get(t), '{:.1f}')} "
                               f"({frames.get(t, 0)})" for t in tasks))
    lines += [verdict("full", other, test) for other, test in report.get("paired", {}).items()]
    tests = report.get("open_loop_paired", {})
    lines += [error_verdict("full", other, "held-out action MSE", test)
              for other, test in tests.get("val_mse", {}).items()]
    lines += [error_verdict("full", other, "afd peak error", test)
              for other, test in tests.get("afd_peak_error", {}).items()]
    if "human_table" in report:
        lines += human_table_lines(report["human_table"])
    if "overfit" in report:
        lines.append(overfit_line(report["overfit"]))
    return "\n".join(lines)


def _bars_with_intervals(ax, x, rates: list[float], cis: list | None, **kw) -> None:
    """Bars of success rates with their 95% Wilson intervals (``cis``: [low, high] per bar, None for none) as error
    bars."""
    ax.bar(x, rates, **kw)
    if cis:
        ax.errorbar(x, rates, yerr=[[r - c[0] for r, c in zip(rates, cis)], [c[1] - r for r, c in zip(rates, cis)]],
                    fmt="none", ecolor="k", elinewidth=0.7, capsize=1.5)


def _intervals(rates: list[float], n: int | None) -> list | None:
    """The Wilson intervals of rates over ``n`` episodes each (None without a count)."""
    return [success_interval(round(r * n), n) for r in rates] if n else None


def _p(test: dict | None) -> str:
    return "" if test is None else f" (p = {test['p']:.2g} vs full)"


def plot(report: dict, path: Path) -> None:
    """The report as a picture: closed-loop success by task with 95% Wilson intervals and each policy's exact McNemar
    p against the full model, held-out action MSE with the Wilcoxon p, the afd peak error against the mean field,
    and the human x affordance table where the run has it; the title names the split, size, time and commit."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks, settings = report["task_list"], report["settings"]
    paired, ol_tests = report.get("paired", {}), report.get("open_loop_paired", {})
    who = ([(v, v) for v in VARIANTS if v in report] + [(r, label) for r, (label, _) in RIDGES.items() if r in report]
           + [("scripted", "scripted expert")])
    colours = {key: f"C{i}" for i, key in enumerate([*VARIANTS, *RIDGES, "scripted"])}  # one per policy, all panels
    human = report.get("human_table")
    names = [v for v in VARIANTS if v in report] + [r for r in RIDGES if r in report] + ["task_mean", "zero"]
    ratios = [3, max(1.3, 0.22 * len(names)), 1.6] + ([1.6] if human else [])
    fig, axes = plt.subplots(1, len(ratios), figsize=(14 + 3 * bool(human), 4.4), gridspec_kw={"width_ratios": ratios})
    n = settings.get("eval_episodes")
    x = np.arange(len(tasks) + 1)
    width = 0.8 / len(who)
    for i, (key, label) in enumerate(who):
        values = [report[key]["tasks"].get(t, 0.0) for t in tasks] + [report[key]["success"]]
        offset = x + (i - (len(who) - 1) / 2) * width
        _bars_with_intervals(axes[0], offset[:-1], values[:-1], _intervals(values[:-1], n), width=width,
                             color=colours[key], label=label + _p(paired.get(key)))
        _bars_with_intervals(axes[0], offset[-1:], values[-1:], _intervals(values[-1:], n and n * len(tasks)),
                             width=width, color=colours[key])
    axes[0].set_xticks(x, [*tasks, "mean"], fontsize=8)
    axes[0].set_ylim(0, 1.4)
    axes[0].set_yticks(np.linspace(0, 1, 6))
    axes[0].set_ylabel("closed-loop success (95% Wilson)")
    axes[0].legend(fontsize=6, ncol=2, loc="upper left", title="exact McNemar p against full", title_fontsize=6)
    axes[1].bar(range(len(names)), [report[n]["val_mse"] for n in names],
                color=[colours.get(n, "tab:gray") for n in names])
    tested = ol_tests.get("val_mse", {})
    labels = [SHORT_NAMES.get(n, n) + (f"\np={tested[n]['p']:.2g}" if n in tested else "") for n in names]
    axes[1].set_xticks(range(len(names)), labels, rotation=60, fontsize=6)
    held = report.get("held_out", {}).get("split", "val")
    axes[1].set_title(f"held-out ({held}) action MSE (normalised)\nWilcoxon p against full, per episode", fontsize=8)
    full, mean_field = report.get("full", {}), report["task_mean"]
    groups = [*tasks, "all"] if full.get("afd_peak_error_tasks_px") else ["all"]

    def afd_of(row: dict) -> list[float]:
        per_task = row.get("afd_peak_error_tasks_px") or {}
        return [(per_task.get(g) if g != "all" else row.get("afd_peak_error_px")) or 0.0 for g in groups]

    x = np.arange(len(groups))
    axes[2].bar(x - 0.2, afd_of(full), 0.4, label="full", color=colours["full"])
    axes[2].bar(x + 0.2, afd_of(mean_field), 0.4, label="per-task mean field", color="tab:gray")
    if full.get("codec_peak_error_px") is not None:
        axes[2].axhline(full["codec_peak_error_px"], color="k", linestyle="--", linewidth=0.8,
                        label="codec reconstruction")
    axes[2].set_xticks(x, [g.removesuffix("-v3") for g in groups], fontsize=7, rotation=30)
    afd_test = ol_tests.get("afd_peak_error", {}).get("task_mean")
    axes[2].set_title(f"afd peak error (px), held-out ({held})"
                      + (f"\nall: Wilcoxon p = {afd_test['p']:.2g} vs mean field, per episode" if afd_test else ""),
                      fontsize=8)
    axes[2].legend(fontsize=6)
    if human:
        kinds = [("all", "all tasks"), ("robot_tasks", "robot-covered"), ("human_only_tasks", "human-only")]
        x = np.arange(len(kinds))
        for i, row in enumerate(human["rows"]):
            cells = [row[k] for k, _ in kinds]
            rates = [c["rate"] if c else 0.0 for c in cells]
            cis = [c["ci"] if c else [0.0, 0.0] for c in cells]
            _bars_with_intervals(axes[3], x + (i - 1.5) * 0.2, rates, cis, width=0.2,
                                 color=colours[row["variant"]], label=HUMAN_TABLE_NAMES[row["variant"]])
        axes[3].set_xticks(x, [label for _, label in kinds], fontsize=7)
        axes[3].set_ylim(0, 1.1)
        axes[3].set_title("human x affordance (paper Q2), 95% Wilson", fontsize=8)
        axes[3].legend(fontsize=6)
    commit = report.get("commit")
    first = settings.get("first_episode") or 0
    episodes = f"episodes {first}-{first + n - 1}" if first and n else f"{n} episodes"
    fig.suptitle(f"policy benchmark, {settings.get('split', 'dev')} split: {episodes} per task, "
                 f"{report['seconds'] / 60:.0f} min this invocation"
                 + (f", commit {commit[:12]}{'+dirty' if commit.endswith('+dirty') else ''}" if commit else ""),
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def episodes_table(report: dict) -> str:
    """The closed-loop evaluator's table: per task and overall, the policy's and the scripted expert's successes
    with their 95% Wilson intervals and mean closest approach."""
    def cell(r: dict) -> str:
        ci = interval(r)
        return f"{r['rate']:.2f} ({r['successes']}/{r['episodes']}) [{ci[0]:.2f}, {ci[1]:.2f}]"

    lines = [f"{'task':<18} {'policy [95% CI]':>28} {'scripted expert [95% CI]':>28}   closest approach (cm): "
             "policy / scripted"]
    for task, row in [*report["tasks"].items(), ("overall", report["overall"])]:
        closest = " / ".join("-" if r.get("closest_cm") is None else f"{r['closest_cm']:.1f}"
                             for r in (row["policy"], row["scripted"]))
        lines.append(f"{task:<18} {cell(row['policy']):>28} {cell(row['scripted']):>28}   {closest}")
    return "\n".join(lines)
