"""Scored decoding's option scoring: the prefix tree (``embedded._score_options``) against one
decode per option (the method it replaced, restated here as the baseline), side by side on the
same states: time, tokens through the model, and whether both pick the same option.

    PYTHONPATH=$PWD python benchmarks/bench_option_scoring.py --threads 2 --seeds 1000-1002

States: the optimal rollouts of held-out bottles and blocks scenes, single-agent prompts, the
shipped adapter. Both methods start from the same cached prompt. Prints one summary line.
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Any

from drma_hw.cli._scenes import generate_scene
from drma_hw.description import load_description

from drma_agents import prompts
from drma_agents.dialogue import scored_options
from drma_agents.providers import embedded
from drma_agents.providers.chat_tokens import chat_formatter, option_tokens, prompt_tokens
from drma_agents.search import fewest_steps
from drma_agents.skills import apply_step
from drma_agents.world import initial_state


def per_option(llm: Any, prompt: list[int], seqs: list[list[int]]) -> tuple[list[float], int]:
    """The baseline: the shared beginning once, then each option's rest in a decode of its own."""
    depth = min(embedded._split_at(seqs, list(range(len(seqs))), 0), min(len(q) for q in seqs) - 1)
    embedded._eval_prompt(llm, prompt + seqs[0][:depth])
    lp, pos = embedded._next_logprobs(llm), len(prompt) + depth
    scores, tokens = [], 0
    for q in seqs:
        total = float(lp[q[depth]])
        if len(q) > depth + 1:
            rows = embedded._decode_run(llm, q[depth:-1], pos)
            tokens += len(q) - depth - 1
            total += float(sum(rows[k, q[depth + 1 + k]] for k in range(len(q) - depth - 1)))
        scores.append(total)
    return scores, tokens


def tree_tokens(seqs: list[list[int]], depth: int) -> int:
    """Tokens the prefix tree evaluates after the shared beginning (each trie edge once; a leaf's last token never)."""
    distinct = {tuple(q[: k + 1]) for q in seqs for k in range(depth, len(q) - 1)}
    return len(distinct)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1000-1002")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    a, _, b = args.seeds.partition("-")
    desc = load_description(None)
    client = embedded.EmbeddedClient(n_threads=args.threads)
    llm = client._load()
    fmt = chat_formatter(llm)
    t_base, t_tree, n_base, n_tree, same, n = [], [], 0, 0, 0, 0
    for family in ("bottles", "blocks"):
        for seed in range(int(a), int(b or a) + 1):
            layout = generate_scene(family, seed, desc).layout
            state = initial_state(layout)
            for r, step in enumerate(fewest_steps(layout, start=state, max_steps=16).plan or (), 1):
                msgs = [{"role": "system", "content": prompts.single_system(layout)}, {"role": "user", "content": prompts.single_turn(layout, state, r, [])}]
                prompt = prompt_tokens(llm, msgs, fmt)
                seqs = option_tokens(llm, scored_options(layout, state, r, True))
                embedded._eval_prompt(llm, prompt)  # both start from the same cached prompt
                t0 = time.perf_counter()
                base, tokens = per_option(llm, prompt, seqs)
                t1 = time.perf_counter()
                tree = embedded._score_options(llm, prompt, seqs)
                t2 = time.perf_counter()
                depth = min(embedded._split_at(seqs, list(range(len(seqs))), 0), min(len(q) for q in seqs) - 1)
                t_base.append(t1 - t0)
                t_tree.append(t2 - t1)
                n_base, n_tree = n_base + tokens, n_tree + tree_tokens(seqs, depth)
                same += max(range(len(base)), key=base.__getitem__) == max(range(len(tree)), key=tree.__getitem__)
                n += 1
                state = apply_step(layout, state, step)
    print(
        f"{n} states, {args.threads} threads: per option median {statistics.median(t_base) * 1e3:.0f} ms, prefix tree {statistics.median(t_tree) * 1e3:.0f} ms "
        f"(median of per-state ratios {statistics.median(t / s for s, t in zip(t_base, t_tree)):.2f}); tokens {n_base} vs {n_tree}; same choice {same}/{n}"
    )


if __name__ == "__main__":
    main()
