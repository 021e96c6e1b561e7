"""``drma-hw bench``: ASR, ANS, ANP, AET per scene group × LLM × mode × feedback, with the oracle.

Scenes come from one of three sources: the paper's built-in tasks (``--tasks``, seeds
``--seed`` .. ``--seed + --trials - 1``), scene files (``--scenes GLOB``), or a task family
generated on the fly (``--family NAME --seeds A-B``: each seed's scene is written to
``<out>/scenes/`` first, so every trial can be rerun on its file). Seeds 0–999 may train,
seeds ≥ 1000 only evaluate; the table says which were used.

Every trial is one ``drma-hw run`` (same code path, same run folder), independent of the
others, so the grid runs on a local process pool (``--jobs N``, the default) or on a Ray
cluster (``--ray ADDRESS``, the optional ``[ray]`` extra), with the same outputs. A trial
that raises is a failed trial with its error. Each finished trial is appended to
``trials.jsonl`` and the tables are rewritten, so an interrupted grid keeps what it did.

Besides the LLMs asked for (``--llm``, comma-separated), every group gets the oracle row
(``--llm search``: the search optimum spoken through the same dialogue and validation), the
upper bound; ``--no-oracle`` leaves it out.

Writes into ``--out`` (default ``runs/bench-<time>``): ``bench.md`` (the table, the paper's
figures for the built-in tasks, refusals by stage, the exact command), ``bench.csv`` (one
row per group), ``trials.jsonl`` and ``trials.csv`` (one row per trial), ``bench.png`` and
every trial's run folder.
"""

from __future__ import annotations

import argparse
import csv
import glob
import json
import multiprocessing
import os
import platform
import sys
import time
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from ..errors import DrmaError
from ._common import emit, robot_description, table

TASKS = ("bottles-1", "bottles-2", "rope", "blocks")
FAMILIES = ("bottles", "blocks", "rope")  # = drma_sim.families.FAMILIES (checked by the tests)
ORACLE = "search"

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


def _csv_list(choices: tuple[str, ...]):
    def parse(text: str) -> list[str]:
        items = [t.strip() for t in text.split(",") if t.strip()]
        bad = [t for t in items if t not in choices]
        if bad or not items:
            raise argparse.ArgumentTypeError(f"{text!r}: choose from {', '.join(choices)} (comma-separated)")
        return items
    return parse


def _seed_range(text: str) -> range:
    lo, sep, hi = text.partition("-")
    try:
        a, b = int(lo), int(hi) if sep else int(lo)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected seeds as A-B (inclusive), e.g. 1000-1099") from None
    if a < 0 or b < a:
        raise argparse.ArgumentTypeError(f"{text!r}: expected 0 <= A <= B")
    return range(a, b + 1)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="N seeded trials per scene group × LLM × mode × feedback, the oracle beside them; Markdown + CSV + plot")
    src = p.add_argument_group("scenes (one source)")
    src.add_argument("--tasks", type=_csv_list(TASKS), default=None, help="built-in tasks, comma-separated (default: all four)")
    src.add_argument("--scenes", default=None, metavar="GLOB", help="scene files (quote the pattern, e.g. 'scenes/*.toml')")
    src.add_argument("--family", choices=FAMILIES, default=None, help="a task family generated on the fly (with --seeds)")
    src.add_argument("--seeds", type=_seed_range, default=None, metavar="A-B", help="--family: scene seeds (>= 1000: evaluation only)")
    src.add_argument("--bottles", type=int, default=None, help="--family bottles: bottles per scene (1-6; default: drawn)")
    src.add_argument("--kinds", type=int, default=None, help="--family bottles: kinds per scene (1-3; default: drawn)")
    src.add_argument("--blocks", type=int, default=None, help="--family blocks: blocks per scene (2-5; default: drawn)")
    p.add_argument("--modes", type=_csv_list(("drma", "single")), default=["drma", "single"])
    p.add_argument("--feedback", type=_csv_list(("on", "off")), default=["on", "off"])
    p.add_argument("--trials", type=int, default=3, help="--tasks: trials per group (seeds --seed .. --seed + N - 1)")
    p.add_argument("--seed", type=int, default=0, help="--tasks: first seed (scene placement and LLM)")
    p.add_argument("--llm", default=None, help="comma-separated: embedded (default), ollama:MODEL, script:FILE, search (the oracle)")
    p.add_argument("--no-oracle", action="store_true", help="leave out the oracle row (--llm search, DRMA, feedback on)")
    p.add_argument("--host", default=None, help="Ollama server URL")
    p.add_argument("--backend", choices=("symbolic", "mujoco", "vcan"), default="symbolic",
                   help="symbolic: planning only (default); mujoco/vcan: every step executed on the twin")
    p.add_argument("--jobs", type=int, default=1, help="worker processes of the local pool (default 1)")
    p.add_argument("--threads", type=int, default=None, help="llama.cpp threads per trial (default: 2 with one job, else 1)")
    p.add_argument("--ray", default=None, metavar="ADDRESS", help="run the trials on a Ray cluster (ADDRESS, or 'local' to start one here)")
    p.add_argument("--rounds", type=int, default=None, metavar="T", help="rounds per trial (default: the scene's step limit)")
    p.add_argument("--replans", type=int, default=5, metavar="K", help="planning attempts per round (default 5)")
    p.add_argument("--turns", type=int, default=4, help="dialogue messages per attempt (default 4)")
    p.add_argument("--max-tokens", type=int, default=160)
    p.add_argument("--temperature", type=float, default=0.0)
    p.add_argument("--masked", action="store_true", help="feasibility-masked decoding")
    p.add_argument("--decoding", choices=("free", "score"), default="free", help="free generation or log-probability scoring of the feasible steps")
    p.add_argument("--adapter", default=None, metavar="FILE|none", help="embedded: LoRA adapter (default: the shipped one; none: bare model)")
    p.add_argument("--out", type=Path, default=None, metavar="DIR", help="output folder (default runs/bench-<time>)")
    p.set_defaults(func=cmd_bench)


# --------------------------------------------------------------------------- what to run
@dataclass(frozen=True)
class SceneCase:
    """One scene of the grid: its group (row label), how ``drma-hw run`` names it, its seed and optimum."""

    group: str
    ref: str  # built-in task name or scene file path
    seed: int
    optimum: int | None


@dataclass(frozen=True)
class TrialSpec:
    """One trial: a scene case, an LLM, a mode and feedback, and where its run folder goes."""

    group: str
    scene: str
    seed: int
    optimum: int | None
    llm: str
    mode: str
    feedback: bool
    out: str


def _optimum(layout: Any) -> int | None:
    from drma_agents.search import fewest_steps

    return fewest_steps(layout, max_steps=max(layout.max_steps, 40)).steps


def scene_cases(args: argparse.Namespace, out: Path, log: Any) -> list[SceneCase]:
    """The scenes the arguments name (family scenes are generated and written first)."""
    sources = [n for n, v in (("--tasks", args.tasks), ("--scenes", args.scenes), ("--family", args.family)) if v]
    if len(sources) > 1:
        raise DrmaError(f"give one scene source, not {' and '.join(sources)}")
    if args.seeds is not None and not args.family:
        raise DrmaError("--seeds goes with --family (built-in tasks take --seed and --trials)")
    desc = robot_description(args)
    if args.family:
        if args.seeds is None:
            raise DrmaError("--family needs --seeds A-B (e.g. --seeds 1000-1099; seeds >= 1000 are for evaluation)")
        from drma_sim.families import generate_scene
        from drma_sim.scene_file import save_scene_file
        from drma_sim.scene_spec import Reach

        options = {k: getattr(args, k) for k in ("bottles", "kinds", "blocks") if getattr(args, k) is not None}
        group = args.family + "".join(f" {k}={v}" for k, v in options.items())
        reach = Reach.of(desc)
        (out / "scenes").mkdir(parents=True, exist_ok=True)
        cases = []
        for seed in args.seeds:
            scene = generate_scene(args.family, seed, desc, reach=reach, **options)
            path = save_scene_file(scene, out / "scenes" / f"{args.family}-{seed}.toml")
            cases.append(SceneCase(group, str(path), seed, _optimum(scene.layout)))
            log.write(f"scene {path.name}: {len(scene.layout.objects)} objects, optimum {cases[-1].optimum}, limit {scene.layout.max_steps}\n")
            log.flush()
        return cases
    if args.scenes:
        from drma_sim.scene_file import load_scene_file

        paths = sorted(glob.glob(args.scenes, recursive=True))
        if not paths:
            raise DrmaError(f"--scenes {args.scenes!r} matches no file")
        cases = []
        for path in paths:
            scene = load_scene_file(path, desc)  # a broken file stops the grid before it starts, naming the entry
            source = (scene.spec.extra.get("source") or {}) if scene.spec is not None else {}
            cases.append(SceneCase(str(source.get("family") or Path(path).stem), path, scene.layout.seed, _optimum(scene.layout)))
        return cases
    from drma_sim.scenes import build_scene

    return [SceneCase(task, task, args.seed + k, _optimum(build_scene(task, desc, args.seed + k).layout))
            for task in args.tasks or TASKS for k in range(args.trials)]


def trial_specs(args: argparse.Namespace, cases: list[SceneCase], out: Path) -> list[TrialSpec]:
    """The grid: every case × LLM × mode × feedback, then the oracle row per case."""
    llms = [x.strip() for x in (args.llm or "embedded").split(",") if x.strip()]
    specs = []
    for llm in llms:
        for mode in args.modes:
            for fb in args.feedback:
                specs += [TrialSpec(c.group, c.ref, c.seed, c.optimum, llm, mode, fb == "on", "") for c in cases]
    if not args.no_oracle and ORACLE not in llms:
        specs += [TrialSpec(c.group, c.ref, c.seed, c.optimum, ORACLE, "drma", True, "") for c in cases]
    named = []
    for s in specs:
        label = Path(s.scene).stem if s.scene.endswith(".toml") else f"{s.scene}-{s.seed}"
        llm = s.llm.partition(":")[0]
        named.append(TrialSpec(**{**asdict(s), "out": str(out / "trials" / f"{label}-{llm}-{s.mode}-fb{'on' if s.feedback else 'off'}")}))
    return named


def trial_argv(args: argparse.Namespace, spec: TrialSpec, threads: int) -> list[str]:
    """The ``drma-hw run`` command line of one trial (recorded with it)."""
    argv = ["run", spec.scene, "--backend", args.backend, "--mode", spec.mode, "--feedback" if spec.feedback else "--no-feedback",
            "--seed", str(spec.seed), "--out", spec.out, "--replans", str(args.replans), "--turns", str(args.turns),
            "--max-tokens", str(args.max_tokens), "--temperature", str(args.temperature), "--threads", str(threads),
            "--quiet", "--no-video", "--llm", spec.llm]
    if args.host:
        argv += ["--host", args.host]
    if args.rounds is not None:
        argv += ["--rounds", str(args.rounds)]
    if args.masked:
        argv.append("--masked")
    if spec.llm.partition(":")[0] == "embedded":  # the model's decoding and adapter; the oracle and others keep theirs
        if args.decoding != "free":
            argv += ["--decoding", args.decoding]
        if args.adapter:
            argv += ["--adapter", args.adapter]
    if args.backend != "symbolic":
        argv += ["--realtime-off"]
    return argv


# --------------------------------------------------------------------------- one trial (in a worker)
def run_one(robot: str | None, argv: list[str], spec: dict[str, Any]) -> dict[str, Any]:
    """One trial in a worker (process or Ray task): the ``run`` command's own code. Returns
    its record; a trial that raises is a failed trial carrying its error, never a lost one."""
    from drma_agents.benchmark import failed_record

    from . import build_parser
    from .run import run_trial

    record = {**spec, "argv": "drma-hw " + " ".join(argv)}
    try:
        args = build_parser().parse_args((["--robot", robot] if robot else []) + argv)
        metrics = run_trial(args, None)
    except Exception as exc:  # noqa: BLE001 — any failure of one trial is recorded, the grid goes on
        return failed_record(record, exc)
    return {**metrics, **record, "refusals": refusals(Path(spec["out"]) / "transcript.jsonl", metrics.get("failures", {}))}


def refusals(transcript: Path, fallback: dict[str, int]) -> dict[str, int]:
    """Refusals of one trial by stage, from its transcript: failed verdicts, and steps that did
    not run (execution: refused by the safety layer, failed in motion, or — in the ablation —
    no readable plan at all, which the runner's own failure counts leave out)."""
    from drma_agents.transcript import read_transcript

    if not transcript.is_file():
        return dict(fallback)
    out: dict[str, int] = {}
    for r in read_transcript(transcript):
        if r["type"] == "verdict" and not r["ok"]:
            out[r["stage"]] = out.get(r["stage"], 0) + 1
        elif r["type"] == "step" and not r["ok"]:
            out["execution"] = out.get("execution", 0) + 1
    return out


# --------------------------------------------------------------------------- executors
Call = tuple[str | None, list[str], dict[str, Any]]


def local_results(calls: list[Call], jobs: int) -> Iterator[tuple[Call, dict[str, Any]]]:
    """Trials on a local process pool, yielded as they finish."""
    from drma_agents.benchmark import failed_record

    # Fresh interpreters, not forks: a fork of a process that has started BLAS/OpenMP threads
    # (numpy, pinocchio) can crash llama.cpp in the child.
    with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {pool.submit(run_one, *c): c for c in calls}
        for fut in as_completed(futures):
            c = futures[fut]
            try:
                yield c, fut.result()
            except Exception as exc:  # noqa: BLE001 — the worker process itself died (e.g. out of memory)
                yield c, failed_record({**c[2], "argv": "drma-hw " + " ".join(c[1])}, exc)


def ray_results(calls: list[Call], address: str) -> Iterator[tuple[Call, dict[str, Any]]]:
    """The same trials as Ray tasks (``address``: a cluster, or ``local`` for one started
    here), yielded as they finish. The run folders are written where each task runs: give
    ``--out`` on a filesystem the cluster shares to keep the transcripts together."""
    from drma_agents.benchmark import failed_record

    try:
        import ray
    except ImportError:
        raise DrmaError("--ray needs the ray package: pip install 'drma-hw[ray]'") from None
    started = not ray.is_initialized()
    if started:
        ray.init(address=None if address == "local" else address, include_dashboard=False, log_to_driver=False)
    try:
        task = ray.remote(run_one)
        pending = {task.remote(*c): c for c in calls}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                c = pending.pop(ref)
                try:
                    yield c, ray.get(ref)
                except Exception as exc:  # noqa: BLE001 — a lost worker or node fails its trial, not the grid
                    yield c, failed_record({**c[2], "argv": "drma-hw " + " ".join(c[1])}, exc)
    finally:
        if started:
            ray.shutdown()


# --------------------------------------------------------------------------- outputs
def _pct(x: float | None) -> str:
    return "" if x is None else f"{100 * x:.0f}%"


def _num(x: float | None, fmt: str = "{:.1f}") -> str:
    return "" if x is None else fmt.format(x)


def _llm_label(llm: str) -> str:
    return "oracle (search)" if llm == ORACLE else llm


HEADER = ["scenes", "seeds", "LLM", "mode", "feedback", "N", "ASR [95% CI]", "ANS", "optimum", "ANS/opt", "ANP", "AET",
          "refused: format / capability / safety / execution", "errors"]


def row_cells(r: Any) -> list[str]:
    return [r.group, r.seeds, _llm_label(r.llm), "DRMA" if r.mode == "drma" else "single", "yes" if r.feedback else "no", str(r.trials),
            f"{_pct(r.asr)} [{_pct(r.asr_low)}, {_pct(r.asr_high)}]", _num(r.ans), _num(r.optimum), _num(r.ans_over_optimum, "{:.2f}"),
            _num(r.anp), _num(r.aet_s, "{:.1f} s"), " / ".join(str(r.refused[s]) for s in ("format", "capability", "safety", "execution")),
            str(r.errors)]


def markdown(rows: list[Any], command: str, machine: str, wall: float, done: int, total: int, errors: list[str]) -> str:
    lines = ["| " + " | ".join(HEADER) + " |", "|" + "---|" * len(HEADER)]
    lines += ["| " + " | ".join(row_cells(r)) + " |" for r in rows]
    paper = [(r, PAPER[(r.group, r.mode, r.feedback)]) for r in rows if (r.group, r.mode, r.feedback) in PAPER and r.llm != ORACLE]
    text = ["# Benchmark", "", f"Command: `{command}`", "", f"Machine: {machine}; {done} of {total} trials in {wall:.0f} s"
            + ("" if done == total else " (incomplete: the rows hold the trials that finished)") + ".", "", *lines, "",
            "ASR: success rate with its 95 % Wilson interval; ANS: executed steps; optimum: the search's fewest steps (mean over "
            "the group's scenes); ANS/opt: steps / optimum, mean over the successful trials; ANP: planning iterations (replans "
            "included); AET: wall time per trial (dialogue + validation + execution). Averages include failed trials (which spend "
            "the whole round limit); a trial that raised counts as failed (errors). The oracle (`--llm search`) is the search "
            "optimum spoken through the same dialogue and validation: the upper bound. Seeds 0-999 may be used for training, "
            "seeds >= 1000 only for evaluation."]
    if paper:
        text += ["", "The paper's figures (SPEC §9) for the built-in tasks:", "", "| task | mode | feedback | ASR | ANS | ANP | AET |",
                 "|---|---|---|---|---|---|---|"]
        text += [f"| {r.group} | {'DRMA' if r.mode == 'drma' else 'single'} | {'yes' if r.feedback else 'no'} | {_pct(p[0])} | {p[1]:.1f} | "
                 f"{p[2]:.1f} | {_num(p[3], '{:.2f} s')} |" for r, p in paper]
    if errors:
        text += ["", "Trials that raised:", *[f"- {e}" for e in errors]]
    return "\n".join(text) + "\n"


def write_tables(out: Path, rows: list[Any], records: list[dict[str, Any]], header_md: str) -> None:
    (out / "bench.md").write_text(header_md, encoding="utf-8")
    with (out / "bench.csv").open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(["group", "seeds", "llm", "mode", "feedback", "trials", "successes", "asr", "asr_low", "asr_high", "ans", "optimum",
                    "ans_over_optimum", "anp", "aet_s", *(f"refused_{s}" for s in ("format", "capability", "safety", "execution")), "errors"])
        for r in rows:
            w.writerow([r.group, r.seeds, r.llm, r.mode, r.feedback, r.trials, r.successes, r.asr, r.asr_low, r.asr_high, r.ans, r.optimum,
                        r.ans_over_optimum, r.anp, r.aet_s, *r.refused.values(), r.errors])
    keys = ["group", "scene", "seed", "llm", "mode", "feedback", "success", "steps", "optimum", "planning_iterations", "execution_time_s",
            "motion_time_s", "safety_violations", "llm_calls", "refusals", "error", "out", "argv"]
    with (out / "trials.csv").open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(keys)
        for t in records:
            w.writerow([json.dumps(t.get(k)) if k == "refusals" else t.get(k) for k in keys])


def plot(rows: list[Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    labels = [f"{r.group}\n{_llm_label(r.llm)} {r.mode} fb {'yes' if r.feedback else 'no'}" for r in rows]
    x = np.arange(len(rows))
    fig, axes = plt.subplots(4, 1, figsize=(max(8, 1.1 * len(rows)), 11), sharex=True)
    asr = np.array([r.asr for r in rows])
    axes[0].bar(x, asr, 0.6)
    axes[0].errorbar(x, asr, yerr=[asr - [r.asr_low for r in rows], np.array([r.asr_high for r in rows]) - asr], fmt="none", ecolor="k", capsize=4)
    axes[0].set_ylabel("ASR (95% CI)")
    axes[1].bar(x, [r.ans for r in rows], 0.6, label="ANS")
    axes[1].plot(x, [r.optimum if r.optimum is not None else np.nan for r in rows], "k_", ms=18, mew=2, label="optimum (search)")
    axes[1].legend(fontsize=8)
    axes[1].set_ylabel("steps")
    axes[2].bar(x, [r.anp for r in rows], 0.6)
    axes[2].set_ylabel("ANP (plans)")
    axes[3].bar(x, [r.aet_s for r in rows], 0.6)
    axes[3].set_ylabel("AET (s)")
    for ax in axes:
        ax.grid(axis="y", lw=0.3)
    axes[-1].set_xticks(x, labels, fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# --------------------------------------------------------------------------- command
def cmd_bench(args: argparse.Namespace) -> int:
    from drma_agents.benchmark import TrialLog, summarise

    if args.trials < 1 or args.jobs < 1:
        raise DrmaError("--trials and --jobs must be at least 1")
    out: Path = args.out or Path("runs") / f"bench-{time.strftime('%Y%m%d-%H%M%S')}"
    out.mkdir(parents=True, exist_ok=True)
    log = sys.stderr if args.json else sys.stdout
    cases = scene_cases(args, out, log)
    specs = trial_specs(args, cases, out)
    # llama.cpp threads per trial: jobs × threads ≤ cores. On a loaded machine 1 is faster
    # than 2 (the second thread's barrier waits cost more than it computes): --threads 1.
    threads = args.threads or (1 if (args.jobs > 1 or args.ray) else 2)
    calls: list[Call] = [(args.robot, trial_argv(args, s, threads), asdict(s)) for s in specs]
    trials_log = TrialLog(out / "trials.jsonl")
    trials_log.path.write_text("", encoding="utf-8")
    machine = (f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
               + (f"Ray cluster {args.ray}" if args.ray else f"{args.jobs} local job(s)") + f", load {os.getloadavg()[0]:.1f}")
    command = _command(args)
    records: list[dict[str, Any]] = []
    errors: list[str] = []
    t0 = time.perf_counter()
    results = ray_results(calls, args.ray) if args.ray else local_results(calls, args.jobs)
    for n, (call, rec) in enumerate(results, 1):
        trials_log.append(rec)
        records.append(rec)
        if rec.get("error"):
            errors.append(f"`{rec['argv']}`: {rec['error']}")
        log.write(f"[{n}/{len(calls)}] {rec['group']} seed {rec['seed']} {_llm_label(rec['llm'])} {rec['mode']} feedback "
                  f"{'on' if rec['feedback'] else 'off'}: " + (f"ERROR {rec['error']}" if rec.get("error") else
                  f"{'success' if rec['success'] else 'failed'}, {rec['steps']} steps (optimum {rec['optimum']}), "
                  f"{rec['planning_iterations']} plans, {rec['execution_time_s']:.1f} s") + "\n")
        log.flush()
        rows = summarise(records)
        write_tables(out, rows, records, markdown(rows, command, machine, time.perf_counter() - t0, n, len(calls), errors))
    wall = time.perf_counter() - t0
    rows = summarise(records)
    plot(rows, out / "bench.png")
    text = (table([row_cells(r) for r in rows], HEADER)
            + f"\n\n{len(records)} trials in {wall:.0f} s; results in {out}/ (bench.md, bench.csv, trials.jsonl, trials.csv, bench.png)")
    emit(args, {"groups": [r.as_dict() for r in rows], "out": str(out), "wall_s": wall, "errors": errors}, text)
    return 0 if not errors else 2


def _command(args: argparse.Namespace) -> str:
    if args.family:
        parts = ["drma-hw bench", "--family", args.family, "--seeds", f"{args.seeds.start}-{args.seeds.stop - 1}"]
        parts += [f"--{k} {getattr(args, k)}" for k in ("bottles", "kinds", "blocks") if getattr(args, k) is not None]
    elif args.scenes:
        parts = ["drma-hw bench", "--scenes", f"'{args.scenes}'"]
    else:
        parts = ["drma-hw bench", "--tasks", ",".join(args.tasks or TASKS), "--trials", str(args.trials)]
        if args.seed:
            parts += ["--seed", str(args.seed)]
    parts += ["--modes", ",".join(args.modes), "--feedback", ",".join(args.feedback), "--llm", args.llm or "embedded",
              "--backend", args.backend, "--replans", str(args.replans), "--turns", str(args.turns), "--max-tokens", str(args.max_tokens)]
    parts += ["--ray", args.ray] if args.ray else ["--jobs", str(args.jobs)]
    if args.threads:
        parts += ["--threads", str(args.threads)]
    if args.no_oracle:
        parts.append("--no-oracle")
    if args.rounds is not None:
        parts += ["--rounds", str(args.rounds)]
    if args.masked:
        parts.append("--masked")
    if args.decoding != "free":
        parts += ["--decoding", args.decoding]
    if args.adapter:
        parts += ["--adapter", args.adapter]
    return " ".join(parts)
