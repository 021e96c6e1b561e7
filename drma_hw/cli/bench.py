"""``drma-hw bench``: the paper's Tables 4 and 5 — ASR, ANS, ANP, AET per task × mode × feedback.

Every trial is one ``drma-hw run`` (same code path, same run folder) with its own seed,
independent of the others, so the grid runs on several processes
(:class:`concurrent.futures.ProcessPoolExecutor`, ``--jobs``). The symbolic backend
(default) measures planning alone; ``--backend mujoco`` executes every validated step on
the twin and lets its physics decide success.

Writes into ``--out`` (default ``runs/bench-<time>``): ``bench.md`` (our figures beside the
paper's and the search optimum, refusals by stage, the exact command), ``bench.csv`` (one
row per group), ``trials.csv`` (one row per trial), ``bench.png`` and every trial's run folder.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from statistics import mean
from typing import Any

from ..errors import DrmaError
from ._common import emit, table

TASKS = ("bottles-1", "bottles-2", "rope", "blocks")

#: SPEC §9: the paper's Tables 4 and 5 (task, mode, feedback) -> (ASR, ANS, ANP, AET s).
#: Bottle sorting was reported with feedback only.
PAPER: dict[tuple[str, str, bool], tuple[float, float, float, float | None]] = {
    ("rope", "single", True): (0.90, 3.2, 5.2, None), ("rope", "single", False): (0.70, 4.6, 4.6, None),
    ("rope", "drma", True): (1.00, 2.4, 2.9, None), ("rope", "drma", False): (0.80, 3.8, 3.8, None),
    ("blocks", "single", True): (0.70, 7.1, 12.0, None), ("blocks", "single", False): (0.20, 9.3, 9.3, None),
    ("blocks", "drma", True): (0.70, 6.5, 6.8, None), ("blocks", "drma", False): (0.70, 6.9, 6.9, None),
    ("bottles-1", "single", True): (1.00, 6.8, 7.8, 216.86), ("bottles-1", "drma", True): (1.00, 5.0, 5.7, 157.46),
    ("bottles-2", "single", True): (0.90, 7.3, 8.9, 228.61), ("bottles-2", "drma", True): (1.00, 5.0, 5.8, 162.32),
}
STAGES = ("format", "capability", "safety", "execution")


def _csv_list(choices: tuple[str, ...]):
    def parse(text: str) -> list[str]:
        items = [t.strip() for t in text.split(",") if t.strip()]
        bad = [t for t in items if t not in choices]
        if bad or not items:
            raise argparse.ArgumentTypeError(f"{text!r}: choose from {', '.join(choices)} (comma-separated)")
        return items
    return parse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="the paper's Tables 4/5: N seeded trials per task × mode × feedback, Markdown + CSV + plot")
    p.add_argument("--tasks", type=_csv_list(TASKS), default=list(TASKS), help="comma-separated (default: all four)")
    p.add_argument("--modes", type=_csv_list(("drma", "single")), default=["drma", "single"])
    p.add_argument("--feedback", type=_csv_list(("on", "off")), default=["on", "off"])
    p.add_argument("--trials", type=int, default=3, help="trials per group (seeds 0..N-1 after --seed)")
    p.add_argument("--seed", type=int, default=0, help="first seed (scene placement and LLM)")
    p.add_argument("--llm", default=None, help="embedded (default), ollama:MODEL or script:FILE")
    p.add_argument("--host", default=None, help="Ollama server URL")
    p.add_argument("--backend", choices=("symbolic", "mujoco", "vcan"), default="symbolic",
                   help="symbolic: planning only (default); mujoco/vcan: every step executed on the twin")
    p.add_argument("--jobs", type=int, default=1, help="worker processes (default 1)")
    p.add_argument("--rounds", type=int, default=None, metavar="T", help="rounds per trial (default: the scene's 10-step limit)")
    p.add_argument("--replans", type=int, default=5, metavar="K", help="planning attempts per round (default 5)")
    p.add_argument("--turns", type=int, default=4, help="dialogue messages per attempt (default 4)")
    p.add_argument("--max-tokens", type=int, default=160)
    p.add_argument("--temperature", type=float, default=0.0)
    p.add_argument("--masked", action="store_true", help="feasibility-masked decoding")
    p.add_argument("--decoding", choices=("free", "score"), default="free", help="free generation or log-probability scoring of the feasible steps")
    p.add_argument("--adapter", default=None, metavar="FILE|none", help="embedded: LoRA adapter (default: the shipped one; none: bare model)")
    p.add_argument("--out", type=Path, default=None, metavar="DIR", help="output folder (default runs/bench-<time>)")
    p.set_defaults(func=cmd_bench)


# --------------------------------------------------------------------------- trials
def trial_argv(args: argparse.Namespace, task: str, mode: str, feedback: bool, seed: int, out: Path, threads: int) -> list[str]:
    """The ``drma-hw run`` command line of one trial (recorded in trials.csv)."""
    argv = ["run", task, "--backend", args.backend, "--mode", mode, "--feedback" if feedback else "--no-feedback",
            "--seed", str(seed), "--out", str(out), "--replans", str(args.replans), "--turns", str(args.turns),
            "--max-tokens", str(args.max_tokens), "--temperature", str(args.temperature), "--threads", str(threads),
            "--quiet", "--no-video"]
    if args.llm:
        argv += ["--llm", args.llm]
    if args.host:
        argv += ["--host", args.host]
    if args.rounds is not None:
        argv += ["--rounds", str(args.rounds)]
    if args.masked:
        argv.append("--masked")
    if args.decoding != "free":
        argv += ["--decoding", args.decoding]
    if args.adapter:
        argv += ["--adapter", args.adapter]
    if args.backend != "symbolic":
        argv += ["--realtime-off"]
    return argv


def _worker(robot: str | None, argv: list[str]) -> dict[str, Any]:
    """One trial in a worker process: the ``run`` command's own code."""
    from . import build_parser
    from .run import run_trial

    args = build_parser().parse_args((["--robot", robot] if robot else []) + argv)
    try:
        return run_trial(args, None)
    except DrmaError as exc:  # a provider that fails (server down) fails the trial loudly, not the grid silently
        return {"error": str(exc), "argv": argv}


def refusals(trial: dict[str, Any]) -> dict[str, int]:
    """Refusals of one trial by stage, from its transcript: failed verdicts, and steps that did
    not run (execution: refused by the safety layer, failed in motion, or — in the ablation —
    no readable plan at all, which the runner's own failure counts leave out)."""
    from drma_agents.transcript import read_transcript

    path = Path(trial["out"]) / "transcript.jsonl"
    if not path.is_file():
        return dict(trial.get("failures", {}))
    out: dict[str, int] = {}
    for r in read_transcript(path):
        if r["type"] == "verdict" and not r["ok"]:
            out[r["stage"]] = out.get(r["stage"], 0) + 1
        elif r["type"] == "step" and not r["ok"]:
            out["execution"] = out.get("execution", 0) + 1
    return out


def group_rows(trials: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """ASR/ANS/ANP/AET per (task, mode, feedback), failed trials included in the averages."""
    groups: dict[tuple[str, str, bool], list[dict[str, Any]]] = {}
    for t in trials:
        groups.setdefault((t["task"], t["mode"], t["feedback"]), []).append(t)
    rows = []
    for (task, mode, fb), ts in groups.items():
        fails = {s: sum(refusals(t).get(s, 0) for t in ts) for s in STAGES}
        paper = PAPER.get((task, mode, fb))
        rows.append({
            "task": task, "mode": mode, "feedback": "yes" if fb else "no", "trials": len(ts),
            "asr": mean(1.0 if t["success"] else 0.0 for t in ts), "ans": mean(t["steps"] for t in ts),
            "anp": mean(t["planning_iterations"] for t in ts), "aet_s": mean(t["execution_time_s"] for t in ts),
            "motion_s": mean(t.get("motion_time_s", 0.0) for t in ts),
            "safety_violations": sum(t.get("safety_violations", 0) for t in ts),
            "llm_calls": mean(t["llm_calls"] for t in ts),
            **{f"refused_{s}": fails[s] for s in STAGES},
            "paper_asr": paper[0] if paper else None, "paper_ans": paper[1] if paper else None,
            "paper_anp": paper[2] if paper else None, "paper_aet_s": paper[3] if paper else None,
        })
    order = {t: i for i, t in enumerate(TASKS)}
    rows.sort(key=lambda r: (order.get(r["task"], 99), r["mode"] != "single", r["feedback"] != "yes"))
    return rows


def _pattern(reason: str) -> str:
    """A refusal reason with names and numbers blanked, cut at its first clause: a pattern to count."""
    import re

    text = re.sub(r"'[^']*'", "'…'", reason)
    text = re.sub(r"\b(bottle|block|rope|left|right|central|platform|groove|tray)[\w-]*", "X", text)
    text = re.sub(r"-?\d+(\.\d+)?", "N", text)
    return re.split(r"[;.](\s|$)", text, maxsplit=1)[0][:100]


def failure_reasons(trials: list[dict[str, Any]], top: int = 12) -> list[tuple[str, str, int]]:
    """The most common refusals over all trials' transcripts: (stage, pattern, count)."""
    from collections import Counter

    from drma_agents.transcript import read_transcript

    counts: Counter[tuple[str, str]] = Counter()
    for t in trials:
        path = Path(t["out"]) / "transcript.jsonl"
        if not path.is_file():
            continue
        for r in read_transcript(path):
            if r["type"] == "verdict" and not r["ok"]:
                counts[(r["stage"], _pattern(r["reason"] or ""))] += 1
            elif r["type"] == "step" and not r["ok"]:
                counts[("execution", _pattern(r.get("reason") or ""))] += 1
    return [(stage, pat, n) for (stage, pat), n in counts.most_common(top)]


def optimum(robot: str | None, tasks: list[str], seed: int) -> dict[str, int | None]:
    """Fewest steps per task (search over the skill model): the floor of ANS."""
    from drma_agents.search import fewest_steps
    from drma_hw.description import load_description
    from drma_sim.scenes import build_scene

    desc = load_description(robot)
    out = {}
    for task in tasks:
        layout = build_scene(task, desc, seed).layout
        out[task] = fewest_steps(layout, max_steps=max(layout.max_steps, 14)).steps
    return out


# --------------------------------------------------------------------------- outputs
def _pct(x: float | None) -> str:
    return "" if x is None else f"{100 * x:.0f}%"


def _num(x: float | None, fmt: str = "{:.1f}") -> str:
    return "" if x is None else fmt.format(x)


def markdown(rows: list[dict[str, Any]], best: dict[str, int | None], command: str, machine: str, wall: float, errors: list[str],
             reasons: list[tuple[str, str, int]] = ()) -> str:
    head = ["task", "mode", "feedback", "N", "ASR", "ANS", "ANP", "AET", "paper ASR", "paper ANS", "paper ANP", "paper AET", "optimum steps",
            "refused: format / capability / safety / execution"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        lines.append("| " + " | ".join([
            r["task"], "DRMA" if r["mode"] == "drma" else "single", r["feedback"], str(r["trials"]), _pct(r["asr"]), _num(r["ans"]),
            _num(r["anp"]), _num(r["aet_s"], "{:.1f} s"), _pct(r["paper_asr"]), _num(r["paper_ans"]), _num(r["paper_anp"]),
            _num(r["paper_aet_s"], "{:.2f} s"), str(best.get(r["task"], "")),
            " / ".join(str(r[f"refused_{s}"]) for s in STAGES)]) + " |")
    text = ["# Benchmark (paper Tables 4 and 5)", "", f"Command: `{command}`", "", f"Machine: {machine}; wall time {wall:.0f} s.", "",
            *lines, "",
            "ASR: success rate; ANS: executed steps; ANP: planning iterations (replans included); AET: wall time per trial "
            "(dialogue + validation + execution). Averages include failed trials (which spend the whole round limit). "
            "Refusals are counted over all trials of a group, by the validation stage that refused (execution: a step "
            "the environment did not complete, that the safety layer refused in the no-feedback ablation, or an ablation step "
            "with no readable plan at all)."]
    if reasons:
        text += ["", "Most common refusals (names and numbers blanked as X and N):", "", "| stage | reason | count |", "|---|---|---|",
                 *[f"| {st} | {pat.replace('|', '/')} | {n} |" for st, pat, n in reasons]]
    if errors:
        text += ["", "Trials that failed to run:", *[f"- {e}" for e in errors]]
    return "\n".join(text) + "\n"


def plot(rows: list[dict[str, Any]], path: Path, best: dict[str, int | None] | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    labels = [f"{r['task']}\n{r['mode']} fb {r['feedback']}" for r in rows]
    x = np.arange(len(rows))
    fig, axes = plt.subplots(4, 1, figsize=(max(8, 0.9 * len(rows)), 11), sharex=True)
    for ax, key, title in zip(axes, ("asr", "ans", "anp", "aet_s"), ("ASR", "ANS (steps)", "ANP (plans)", "AET (s)")):
        ours = [r[key] for r in rows]
        paper = [r[f"paper_{key}"] if r[f"paper_{key}"] is not None else np.nan for r in rows]
        ax.bar(x - 0.2, ours, 0.4, label="this run")
        ax.bar(x + 0.2, paper, 0.4, label="paper", alpha=0.6)
        if key == "ans" and best:
            ax.plot(x, [best.get(r["task"]) or np.nan for r in rows], "k_", ms=18, mew=2, label="optimum (search)")
            ax.legend(fontsize=8)
        ax.set_ylabel(title)
        ax.grid(axis="y", lw=0.3)
    axes[0].legend(fontsize=8)
    axes[-1].set_xticks(x, labels, fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# --------------------------------------------------------------------------- command
def cmd_bench(args: argparse.Namespace) -> int:
    if args.trials < 1 or args.jobs < 1:
        raise DrmaError("--trials and --jobs must be at least 1")
    out: Path = args.out or Path("runs") / f"bench-{time.strftime('%Y%m%d-%H%M%S')}"
    out.mkdir(parents=True, exist_ok=True)
    threads = 1 if args.jobs > 1 else 2  # llama.cpp threads per trial: jobs × threads ≤ cores
    jobs = []
    for task in args.tasks:
        for mode in args.modes:
            for fb in args.feedback:
                for k in range(args.trials):
                    seed = args.seed + k
                    name = f"{task}-{mode}-fb{fb}-{seed}"
                    jobs.append(trial_argv(args, task, mode, fb == "on", seed, out / name, threads))
    t0 = time.perf_counter()
    trials: list[dict[str, Any]] = []
    errors: list[str] = []
    log = sys.stderr if args.json else sys.stdout
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        futures = {pool.submit(_worker, args.robot, argv): argv for argv in jobs}
        for n, fut in enumerate(as_completed(futures), 1):
            argv = futures[fut]
            res = fut.result()
            if "error" in res:
                errors.append(f"`drma-hw {' '.join(argv)}`: {res['error']}")
                log.write(f"[{n}/{len(jobs)}] ERROR {' '.join(argv[1:8])}: {res['error']}\n")
            else:
                res["argv"] = " ".join(argv)
                trials.append(res)
                log.write(f"[{n}/{len(jobs)}] {res['task']} {res['mode']} feedback {'on' if res['feedback'] else 'off'} seed {res['seed']}: "
                          f"{'success' if res['success'] else 'failed'}, {res['steps']} steps, {res['planning_iterations']} plans, "
                          f"{res['execution_time_s']:.1f} s\n")
            log.flush()
    wall = time.perf_counter() - t0
    if not trials:
        raise DrmaError("no trial ran: " + "; ".join(errors[:3]))
    rows = group_rows(trials)
    best = optimum(args.robot, args.tasks, args.seed)
    machine = f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, {args.jobs} job(s), load {os.getloadavg()[0]:.1f}"
    command = _command(args)
    (out / "bench.md").write_text(markdown(rows, best, command, machine, wall, errors, failure_reasons(trials)), encoding="utf-8")
    with (out / "bench.csv").open("w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]) + ["optimum_steps"])
        w.writeheader()
        for r in rows:
            w.writerow({**r, "optimum_steps": best.get(r["task"])})
    keys = ["task", "mode", "feedback", "seed", "backend", "success", "steps", "planning_iterations", "rounds", "execution_time_s",
            "planning_time_s", "motion_time_s", "safety_violations", "llm_calls", "completion_tokens", "failures", "out", "argv"]
    with (out / "trials.csv").open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(keys)
        for t in sorted(trials, key=lambda t: (t["task"], t["mode"], not t["feedback"], t["seed"])):
            w.writerow([json.dumps(t.get(k)) if k == "failures" else t.get(k) for k in keys])
    plot(rows, out / "bench.png", best)
    text_rows = [[r["task"], r["mode"], r["feedback"], str(r["trials"]), _pct(r["asr"]), _num(r["ans"]), _num(r["anp"]), _num(r["aet_s"], "{:.1f} s"),
                  _pct(r["paper_asr"]), _num(r["paper_ans"]), _num(r["paper_anp"]), str(best.get(r["task"]))] for r in rows]
    text = (table(text_rows, ["task", "mode", "fb", "N", "ASR", "ANS", "ANP", "AET", "paper ASR", "paper ANS", "paper ANP", "optimum"])
            + f"\n\n{len(trials)} trials in {wall:.0f} s; results in {out}/ (bench.md, bench.csv, trials.csv, bench.png)")
    emit(args, {"groups": rows, "optimum": best, "out": str(out), "wall_s": wall, "errors": errors}, text)
    return 0 if not errors else 2


def _command(args: argparse.Namespace) -> str:
    parts = ["drma-hw bench", "--tasks", ",".join(args.tasks), "--modes", ",".join(args.modes), "--feedback", ",".join(args.feedback),
             "--trials", str(args.trials), "--backend", args.backend, "--jobs", str(args.jobs), "--replans", str(args.replans),
             "--turns", str(args.turns), "--max-tokens", str(args.max_tokens)]
    if args.llm:
        parts += ["--llm", args.llm]
    if args.rounds is not None:
        parts += ["--rounds", str(args.rounds)]
    if args.seed:
        parts += ["--seed", str(args.seed)]
    if args.masked:
        parts.append("--masked")
    if args.decoding != "free":
        parts += ["--decoding", args.decoding]
    if args.adapter:
        parts += ["--adapter", args.adapter]
    return " ".join(parts)
