"""``drma-hw run TASK``: the agents plan, the motion layer moves, the backend executes.

Composes the three packages (the only place besides ``bench`` that does): the task scene
from ``drma_sim``, the backend (``mujoco`` twin, ``vcan`` emulated drives with the twin as
their plant, a CAN channel, or ``symbolic`` with no motion at all), the agents' Algorithm 1
runner from ``drma_agents`` with :class:`drma_agents.execution.PhysicalEnvironment` between
them. Observation and the success verdict come from the twin's physics when there is a twin.

Everything a run produces goes into one folder (``--out``, default ``runs/<task>-<time>``):
``transcript.jsonl``, ``metrics.json``, ``motions.json`` (per-motion loop statistics),
``joints.png`` / ``joints.csv`` (measured and commanded joint trajectories), ``twin.mp4``,
``final.png`` and the bus trace when asked (``--trace NAME``: a bare name is put in the folder).
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from pathlib import Path
from typing import Any, TextIO

from ..errors import DrmaError
from ._common import add_timing_arguments, emit, robot_description, to_json

log = logging.getLogger("drma_hw.cli")

TASKS = ("bottles-1", "bottles-2", "rope", "blocks")
SIMULATED = ("mujoco", "vcan", "symbolic")


def register(sub: argparse._SubParsersAction) -> None:
    from ._hardware import add_backend_arguments

    p = sub.add_parser("run", help="plan and execute a task end to end (agents → motion → loop → backend)",
                       description="Plan and execute one task: the agents plan each round, validated steps become motions, "
                                   "the shared control loop executes them on the backend, the scene's own predicate decides.")
    p.add_argument("task", nargs="?", default=None, metavar="TASK",
                   help=f"a built-in task ({', '.join(TASKS)}) or a scene file; or give the file with --scene FILE")
    p.add_argument("--mode", choices=("drma", "single"), default="drma", help="two arm agents in dialogue (default) or one central planner")
    p.add_argument("--feedback", action=argparse.BooleanOptionalAction, default=True,
                   help="validate before executing and tell the agents why a plan failed (default on; --no-feedback: the ablation)")
    p.add_argument("--llm", default=None, metavar="PROVIDER",
                   help="embedded (SmolLM2 in-process, the default), ollama:MODEL, script:FILE (JSONL replies), or search (the oracle: the search optimum as replies)")
    p.add_argument("--host", default=None, help="Ollama server URL (default: OLLAMA_HOST or http://127.0.0.1:11434)")
    p.add_argument("--gguf", default=None, metavar="FILE", help="embedded: another GGUF model file")
    p.add_argument("--out", type=Path, default=None, metavar="DIR", help="run folder (default: runs/<task>-<timestamp>)")
    p.add_argument("--rounds", type=int, default=None, metavar="T", help="rounds per task (default: the scene's 10-step limit)")
    p.add_argument("--replans", type=int, default=5, metavar="K", help="planning attempts per round (default 5)")
    p.add_argument("--turns", type=int, default=4, help="dialogue messages per attempt (default 4)")
    p.add_argument("--temperature", type=float, default=0.0)
    p.add_argument("--max-tokens", type=int, default=160, help="completion tokens per LLM call (default 160)")
    p.add_argument("--masked", action="store_true", help="feasibility-masked decoding")
    p.add_argument("--decoding", choices=("free", "score"), default="free",
                   help="free: generate the reply; score: pick the likeliest feasible step by log-probability (embedded only)")
    p.add_argument("--adapter", default=None, metavar="FILE|none",
                   help="embedded: GGUF LoRA adapter (default: the one shipped for the default model; none: the bare model)")
    p.add_argument("--n-ctx", type=int, default=2048, help="embedded: context tokens")
    p.add_argument("--threads", type=int, default=2, help="embedded: CPU threads")
    p.add_argument("--no-video", action="store_true", help="do not record the twin's MP4")
    p.add_argument("--video-fps", type=int, default=30, metavar="N", help="frames per second of simulated time in twin.mp4 (default 30)")
    p.add_argument("--no-plots", action="store_true", help="do not draw the joint trajectory plot")
    p.add_argument("--quiet", action="store_true", help="no progress lines (the summary is still printed)")
    add_backend_arguments(p)
    add_timing_arguments(p)
    p.set_defaults(func=cmd_run, backend="mujoco", plant="twin")


# --------------------------------------------------------------------------- progress
class Progress:
    """Line-oriented progress: round, who speaks, verdicts, motion. On a TTY the motion line
    updates in place (carriage return); elsewhere (CI logs, pipes) every update is a line."""

    def __init__(self, stream: TextIO | None) -> None:
        self.stream = stream
        self.tty = bool(stream is not None and hasattr(stream, "isatty") and stream.isatty())
        self._open_line = False
        self.round = 0

    def line(self, text: str) -> None:
        if self.stream is None:
            return
        if self._open_line:
            self.stream.write("\n")
            self._open_line = False
        self.stream.write(text + "\n")
        self.stream.flush()

    def _status(self, text: str) -> None:
        if self.stream is None:
            return
        if self.tty:
            self.stream.write("\r\x1b[K" + text)
            self._open_line = True
            self.stream.flush()
        else:
            self.line(text)

    def record(self, rec: dict[str, Any]) -> None:
        """A transcript record as it is written."""
        kind = rec["type"]
        if kind == "run_start":
            self.line(f"{rec['scene']}: {rec['mode']} planning, feedback {'on' if rec['feedback'] else 'off'}, "
                      f"up to {rec['max_rounds']} rounds × {rec['max_replans']} plans")
        elif kind == "llm_call":
            if rec.get("round") != self.round:
                self.round = rec.get("round") or self.round
                self.line(f"round {self.round}")
            reply = " ".join(str(rec.get("reply", "")).split())
            self.line(f"  [{rec.get('attempt')}.{rec.get('turn')}] {rec['agent']} speaks ({rec.get('completion_tokens')} tokens, "
                      f"{rec.get('latency_s', 0):.1f} s): {reply[:110]}{'…' if len(reply) > 110 else ''}")
        elif kind == "verdict":
            if rec["ok"]:
                self.line(f"  verdict: valid — {_plan_text(rec.get('plan'))}")
            else:
                self.line(f"  verdict: refused at {rec['stage']}: {rec['reason']}")
        elif kind == "step":
            self.line(f"  step {'done' if rec['ok'] else 'FAILED'}: {_plan_text(rec.get('plan'))}"
                      + (f" — {rec['reason']}" if rec.get("reason") else ""))
        elif kind == "run_end":
            r = rec["result"]
            self.line(f"{'SUCCESS' if r['success'] else 'not done'}: {r['steps']} steps, {r['plans']} plans, {r['rounds']} rounds")

    def event(self, kind: str, fields: dict[str, Any]) -> None:
        """An execution event from the environment."""
        if kind == "homing":
            self.line(f"homing: {fields['duration_s']:.1f} s joint move to the home posture")
        elif kind == "phase":
            self.line(f"  motion {fields['index']}/{fields['phases']}: {fields['label']}")
        elif kind == "motion":
            self._status(f"    {fields['t_s']:5.1f} / {fields['duration_s']:.1f} s  {fields['label'][:70]}")


def _plan_text(plan: dict | None) -> str:
    if not plan:
        return "(no plan)"
    return f"left_arm: {plan.get('left_arm')}; right_arm: {plan.get('right_arm')}"


def _progress_transcript(path: Path, progress: Progress, env: Any):
    from drma_agents.transcript import Transcript

    class ProgressTranscript(Transcript):
        """The agents' transcript, echoing each record to the progress display (the runner
        has no callback of its own; the transcript sees every event as it happens)."""

        def write(self, kind: str, **fields: Any) -> dict[str, Any]:
            rec = super().write(kind, **fields)
            if env is not None and isinstance(rec.get("round"), int):
                env.round = rec["round"]
            progress.record(rec)
            return rec

    return ProgressTranscript(path)


# --------------------------------------------------------------------------- provider
def provider_choice(args: argparse.Namespace):
    """``--llm`` → ProviderChoice."""
    from drma_agents.llm import default_provider
    from drma_agents.session import ProviderChoice

    spec = args.llm or default_provider()
    kind, _, arg = spec.partition(":")
    if kind == "embedded":
        return ProviderChoice("embedded", args.gguf or (arg or None), None, None, args.n_ctx, args.threads, args.adapter)
    if kind == "ollama":
        model = arg or os.environ.get("OLLAMA_MODEL")
        if not model:
            raise DrmaError("--llm ollama needs a model name: --llm ollama:MODEL (e.g. ollama:qwen2.5:7b)")
        return ProviderChoice("ollama", model, args.host)
    if kind == "script":
        if not arg:
            raise DrmaError("--llm script needs the JSONL file of replies: --llm script:FILE")
        if not Path(arg).is_file():
            raise DrmaError(f"--llm script:{arg}: no such file")
        return ProviderChoice("script", script=Path(arg))
    if kind == "search" and not arg:
        return ProviderChoice("search")
    raise DrmaError(f"--llm {spec!r}: expected embedded, ollama:MODEL, script:FILE or search")


def default_out(task: str) -> Path:
    return Path("runs") / f"{task}-{time.strftime('%Y%m%d-%H%M%S')}"


# --------------------------------------------------------------------------- one trial
def run_trial(args: argparse.Namespace, stream: TextIO | None = None) -> dict[str, Any]:
    """One task end to end; writes the run folder and returns the metrics."""
    from drma_agents.dialogue import LLMSettings
    from drma_agents.runner import RunConfig, run_task
    from drma_agents.session import make_planner, symbolic_world

    from ._hardware import control_period, open_backend
    from ._scenes import is_file_ref, load_scene, scene_label, scene_meta, scene_ref

    desc = robot_description(args)
    args.seed = 0 if args.seed is None else args.seed
    ref = scene_ref(args, "task")
    choice = provider_choice(args)
    scene = load_scene(ref, desc, args.seed)
    args.task = ref if not is_file_ref(ref) else scene.name
    args.scene_file = ref if is_file_ref(ref) else None
    args.scene = scene  # the backend's twin is the task's scene (built once, shared with the agents)
    out: Path = args.out or default_out(scene_label(ref))
    out.mkdir(parents=True, exist_ok=True)
    if args.trace is not None and args.trace.parent == Path("."):
        args.trace = out / args.trace.name
    layout = scene.layout
    settings = LLMSettings(args.seed, args.temperature, args.max_tokens, args.masked, args.decoding)
    planner = make_planner(args.mode, choice, settings, args.turns, layout)
    config = RunConfig(args.replans, args.rounds, args.feedback)
    progress = Progress(None if args.quiet else stream)
    meta = {"provider": choice.as_dict(), "scene_seed": layout.seed if args.scene_file else args.seed, "backend": args.backend,
            "command": "drma-hw run",
            "motion_timing": {"timing": desc.motion.timing, "speed": desc.motion.speed, "jerk_ratio": desc.motion.jerk_ratio},
            **scene_meta(scene)}
    t_start = time.perf_counter()

    if args.backend == "symbolic":
        validator, env = symbolic_world(desc, layout)
        with _progress_transcript(out / "transcript.jsonl", progress, None) as tr:
            result = run_task(layout, planner, validator, env, config, tr, meta=meta)
        metrics = _metrics(args, result, time.perf_counter() - t_start, None, out)
        (out / "metrics.json").write_text(to_json(metrics) + "\n", encoding="utf-8")
        return metrics

    from drma_agents.execution import ExecutionSettings, PhysicalEnvironment
    from drma_agents.validation import SceneKinematics, Validator, with_timing
    from drma_sim.demo import DWELL

    from ..loop import ControlLoop
    from ..motion.step import MotionTiming
    from ..safety import SafetySupervisor

    period = control_period(args, desc)
    # The validator builds the stream the executor plays: it must time it for this loop.
    from ..motion.timescale import TimeScaling

    scaling = TimeScaling.of(desc)  # [motion] of the calibration file, or --timing / --speed
    timing = with_timing(MotionTiming(period=period, dwell_s=DWELL, scaling=scaling))
    validator = Validator(layout, SceneKinematics(desc, layout, motion_check=timing))
    safety = Validator(layout, SceneKinematics(desc, layout, motion_check=timing))
    backend = open_backend(args, desc, period, **_twin_options(args))
    recorder = None
    env = None
    try:
        with backend:
            twin = _twin_of(backend)
            if twin is not None and not args.no_video:
                from drma_sim.render import VideoRecorder

                recorder = VideoRecorder(twin.model, out / "twin.mp4", fps=args.video_fps)
                observed = backend if args.backend == "mujoco" else backend.emulator.plant  # type: ignore[attr-defined]
                observed.add_observer(recorder.maybe_capture)
            backend.enable()
            loop = ControlLoop(backend, SafetySupervisor.for_robot(desc, period), period, realtime=not args.realtime_off,
                               handle_signals=True, rt_priority=args.rt_priority)
            loop.hold()  # supervised from the moment the drives are powered, through every pause of the dialogue
            observe_scene = success_check = None
            if twin is not None:
                observe_scene, success_check = _twin_callables(twin, backend.lock)
            env = PhysicalEnvironment(layout, desc, backend, loop, safety, observe_scene, success_check,
                                      ExecutionSettings(), progress.event)
            try:
                env.go_home()
                with _progress_transcript(out / "transcript.jsonl", progress, env) as tr:
                    result = run_task(layout, planner, validator, env, config, tr, meta={**meta, "period_s": period})
            finally:
                (out / "motions.json").write_text(to_json([m.summary() for m in env.motions]) + "\n", encoding="utf-8")
            # The run is over: power down (ends the hold) before looking at the twin, which the
            # emulated drives would otherwise keep stepping while it is rendered.
            backend.disable()
            report = None
            if twin is not None:
                from drma_sim.render import snapshot
                from drma_sim.success import check_success

                report = check_success(twin)
                try:
                    snapshot(twin.model, twin.data, out / "final.png")
                except Exception as exc:  # rendering is a convenience; the run's figures stand without it
                    log.warning("no final snapshot: %s", exc)
            metrics = _metrics(args, result, time.perf_counter() - t_start, env, out, report, period)
    finally:
        if recorder is not None:
            recorder.close()
    if env is not None:
        if not args.no_plots and env.samples:
            _plot_joints(desc, env, out)
    (out / "metrics.json").write_text(to_json(metrics) + "\n", encoding="utf-8")
    return metrics


def _twin_options(args: argparse.Namespace) -> dict[str, Any]:
    """The task's scene behind the backend: the twin itself (mujoco), the emulated drives'
    plant (vcan, ``--plant twin`` by default); nothing on a real bus."""
    if args.backend == "mujoco":
        return {"plant": None, "scene": args.scene, "seed": args.seed}
    if args.backend == "vcan":
        return {"plant": args.plant, "scene": args.scene, "seed": args.seed}
    return {"plant": None, "scene": None, "seed": None}


def check_run_arguments(args: argparse.Namespace) -> None:
    """Everything ``run`` can refuse from its arguments alone, before anything runs."""
    if args.backend not in SIMULATED and args.realtime_off:
        raise DrmaError("--realtime-off is only for simulated backends (mujoco, vcan, symbolic), not a real bus")
    if args.video_fps is not None and args.video_fps <= 0:
        raise DrmaError(f"--video-fps must be a positive number of frames per second, got {args.video_fps}")
    for name in ("rounds", "replans", "turns", "max_tokens"):
        v = getattr(args, name)
        if v is not None and v < 1:
            raise DrmaError(f"--{name.replace('_', '-')} must be at least 1, got {v}")


def _twin_of(backend: Any):
    if getattr(backend, "name", "") == "mujoco":
        return backend.twin
    plant = getattr(getattr(backend, "emulator", None), "plant", None)
    return getattr(plant, "twin", None)


def _twin_callables(twin: Any, lock: Any):
    """Observation and success check of the twin, each under the backend's lock: between
    motions the hold keeps the emulated drives (and the twin behind them) stepping."""
    from drma_agents.world import Observation
    from drma_sim.observe import observe
    from drma_sim.success import check_success

    def observe_scene() -> Observation:
        with lock:
            o = observe(twin)
        return Observation(objects=o.positions, holding=o.held)

    def success() -> bool:
        with lock:
            return check_success(twin).success

    return observe_scene, success


def _metrics(args: argparse.Namespace, result: Any, wall: float, env: Any, out: Path, report: Any = None, period: float | None = None) -> dict[str, Any]:
    m: dict[str, Any] = {
        "task": args.task, "scene_file": getattr(args, "scene_file", None), "backend": args.backend, "mode": result.mode, "feedback": result.feedback, "masked": result.masked,
        "seed": args.seed, "llm": args.llm or provider_choice(args).provider,
        "success": result.success, "steps": result.steps, "planning_iterations": result.plans, "rounds": result.rounds,
        "execution_time_s": round(result.elapsed_s, 3),  # the paper's AET: the whole trial (dialogue + validation + execution)
        "wall_time_s": round(wall, 3),  # including homing, model loading and recording
        "llm_calls": result.llm_calls, "prompt_tokens": result.prompt_tokens, "completion_tokens": result.completion_tokens,
        "llm_time_s": round(result.llm_s, 3), "failures": result.failures, "out": str(out),
    }
    if env is None:
        m.update(planning_time_s=round(result.elapsed_s, 3), motion_time_s=0.0, safety_violations=0)
        return m
    sv = env.safety_violations()
    m.update(
        planning_time_s=round(result.elapsed_s - env.execute_wall_s, 3),  # dialogue + validation
        execute_wall_s=round(env.execute_wall_s, 3),  # motion planning + streaming, wall clock
        motion_planning_s=round(env.planning_wall_s, 3),
        motion_time_s=round(env.motion_time_s, 3),  # robot time of the motions (simulated time on the twin)
        safety_violations=sv["total"], safety=sv, period_s=period, realtime=not args.realtime_off,
        motions=len(env.motions), refused_by_safety_layer=len(env.refused),
        loop_ticks=sum(m_.result.stats.ticks for m_ in env.motions),
        late_ticks=sum(m_.result.stats.late_ticks for m_ in env.motions),
        trace=str(args.trace) if args.trace else None,
    )
    if report is not None:
        m["physics_success"] = bool(report.success)
        m["physics_reasons"] = list(report.reasons())
        m["arms_home"] = bool(report.arms_home)
        m["placements"] = {p.object: {"ok": bool(p.ok), "position": [round(float(c), 4) for c in p.position]} for p in report.placements}
    return m


def _plot_joints(desc: Any, env: Any, out: Path) -> None:
    import numpy as np

    t = np.array([s[0] for s in env.samples])
    q = np.array([s[1] for s in env.samples])
    qs = np.array([s[2] for s in env.samples])
    step = max(1, len(t) // 4000)
    header = "t_s," + ",".join(f"{n}_measured" for n in desc.joint_names) + "," + ",".join(f"{n}_setpoint" for n in desc.joint_names)
    np.savetxt(out / "joints.csv", np.column_stack([t, q, qs])[::step], delimiter=",", header=header, comments="", fmt="%.5f")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(11, 9), sharex=True)
    groups = [("torso", [desc.index(desc.torso_joint)]), ("left arm", list(desc.arm_indices("left"))), ("right arm", list(desc.arm_indices("right")))]
    for ax, (title, idx) in zip(axes, groups):
        for j in idx:
            line, = ax.plot(t[::step], q[::step, j], lw=1.2, label=desc.joint_names[j])
            ax.plot(t[::step], qs[::step, j], lw=0.6, ls="--", color=line.get_color())
        ax.set_title(title)
        ax.set_ylabel("rad")
        ax.legend(fontsize=7, ncol=4, loc="upper right")
    for rec in env.motions:
        for ax in axes:
            ax.axvline(rec.t_start, color="0.85", lw=0.5, zorder=0)
    axes[-1].set_xlabel("motion time (s); solid measured, dashed setpoint; grey lines: motion starts")
    fig.tight_layout()
    fig.savefig(out / "joints.png", dpi=110)
    plt.close(fig)


# --------------------------------------------------------------------------- command
def cmd_run(args: argparse.Namespace) -> int:
    check_run_arguments(args)
    m = run_trial(args, sys.stdout if not args.json else sys.stderr)
    out = Path(m["out"])
    files = [p.name for p in sorted(out.iterdir())]
    text = (f"\n{args.task} on {args.backend}: {'SUCCESS' if m['success'] else 'not done'} — {m['steps']} steps, "
            f"{m['planning_iterations']} planning iterations, {m['execution_time_s']:.1f} s "
            f"(planning {m['planning_time_s']:.1f} s, motion {m['motion_time_s']:.1f} s), "
            f"safety violations {m['safety_violations']}"
            + (f"\nphysics: {'; '.join(m['physics_reasons'])}" if m.get("physics_reasons") else "")
            + f"\nrun folder: {out}/  ({', '.join(files)})")
    emit(args, m, text)
    return 0
