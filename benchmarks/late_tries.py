"""Where the tries go late in a run, and what a better choice of pairs could give: the true mass of next states not
yet shown, the part of KL(Q‖P) that dominates late (household 10x10 at 20k: about 1.00 of 1.08 nats).

``runs``: from finished runs' replays (``checkpoint.pt`` of a run that kept every transition, the default replay),
at each step T: untried pairs, the mean over pairs of the true mass Q(s'|s, a) of next states never shown, what
that mass is expected to be for the run's tries n(s, a) (Σ Q (1 − Q)^n) and for pairs in turn (the oracle's
tries), and the share of the steps spent at pairs tried 10 times or more (travel through known cells)::

    python benchmarks/late_tries.py runs runs/r31_10a/HouseholdExplore-10x10-v0/surprise_hel --steps 14000 20000

``sample``: a generative sampler (the oracle's setting: any pair at any step, no walking) that takes pairs in turn
until ``--switch`` and then by a rule of what it has seen of each pair (n tries, k distinct next states, K = the most
any pair has): ``turn`` (go on in turn), ``left`` (``intrinsic.covered_rule=left``: (K − k)/(n + K) + (k − 1)/(2n)),
``unseen`` ((K − k)/(n + K)) or ``known`` (the exact expected fall of the pair's KL with one more try, Q known: a
bound no explorer can use). Its model is the counts (c/n on shown next states, e^−10.7 on the others, about what
the one-hot model gives them)::

    python benchmarks/late_tries.py sample --switch 14000 --steps 20000 --seeds 4
"""

from __future__ import annotations

import argparse
import glob
from pathlib import Path

import numpy as np

from hel_torch.config import TrainConfig
from hel_torch.configtools import load_config
from hel_torch.envs import ENV_IDS, World, env_world
from hel_torch.experiments.train import load_checkpoint

UNSHOWN = np.exp(-10.7)  # what a one-hot model gives a next state it has never seen (session 22)
TRAVEL_TRIES = 10


def world_of_run(run_dir: Path) -> World:
    config = load_config(TrainConfig, run_dir / "config.yaml", [])
    return env_world(config.env.id, config.env.map_file, slip=config.env.slip)


def unseen_mass(q: np.ndarray, tries: np.ndarray) -> float:
    """E[true mass of next states not shown] after ``tries`` (``[pairs]``) of pairs with next-state rows ``q``."""
    return float((q * (1.0 - q) ** tries[:, None]).sum(1).mean())


def in_turn(steps: int, pairs: int) -> np.ndarray:
    base, extra = divmod(steps, pairs)
    tries = np.full(pairs, base, dtype=np.float64)
    tries[:extra] += 1
    return tries


def from_runs(run_dirs: list[str], steps: list[int]) -> None:
    for root in run_dirs:
        checkpoints = sorted(glob.glob(f"{root}/seed_*/checkpoint.pt")) or sorted(glob.glob(f"{root}/checkpoint.pt"))
        if not checkpoints:
            raise SystemExit(f"late_tries: no checkpoint.pt under {root}")
        world = world_of_run(Path(checkpoints[0]).parent)
        q = world.transition_matrix().reshape(world.n_cells * 4, world.n_cells)
        rows = {step: [] for step in steps}
        for path in checkpoints:
            replay = load_checkpoint(Path(path))["agent"]["replay"]
            if replay["cursor"] < max(steps) or replay["cursor"] > replay["capacity"]:
                continue  # not finished, or the replay has dropped its first transitions
            pair = replay["cells"] * 4 + replay["actions"]
            for step in steps:
                tries = np.bincount(pair[:step], minlength=len(q)).astype(np.float64)
                shown = np.zeros(q.shape, dtype=bool)
                shown[pair[:step], replay["next_cells"][:step]] = True
                travel = tries[pair[:step]] >= TRAVEL_TRIES  # steps at pairs tried 10+ times by ``step``
                rows[step].append(
                    [(tries == 0).sum(), (q * ~shown).sum(1).mean(), unseen_mass(q, tries), travel.mean()]
                )
        for step in steps:
            if not rows[step]:
                print(f"{root}: no finished run with all {step} transitions")
                continue
            untried, mass, expected, travel = np.mean(rows[step], axis=0)
            print(
                f"{root} T={step}: {len(rows[step])} runs, {untried:.1f} untried pairs, unseen mass {mass:.4f} a pair "
                f"(expected for its tries {expected:.4f}, pairs in turn {unseen_mass(q, in_turn(step, len(q))):.4f}), "
                f"steps at pairs tried {TRAVEL_TRIES}+ times {travel:.3f}"
            )


def count_kl(q: np.ndarray, counts: np.ndarray, tries: np.ndarray) -> np.ndarray:
    """KL(Q‖P) of each pair for the count model: ``[pairs]`` (rows ``q`` and ``counts`` over the K next states)."""
    shown = counts > 0
    missing = (~shown & (q > 0)).sum(1)
    p = np.where(shown, counts / np.maximum(tries, 1)[:, None] * (1 - missing * UNSHOWN)[:, None], UNSHOWN)
    return np.where(q > 0, q * np.log(np.where(q > 0, q, 1.0) / p), 0.0).sum(1)


def expected_fall(q: np.ndarray, counts: np.ndarray, tries: np.ndarray) -> np.ndarray:
    """The exact expected fall of each pair's KL with one more try (Q known)."""
    now = count_kl(q, counts, tries)
    fall = np.zeros(len(q))
    for outcome in range(q.shape[1]):
        more = counts.copy()
        more[:, outcome] += 1
        fall += q[:, outcome] * (now - count_kl(q, more, tries + 1))
    return fall


def sample(env_id: str, total: int, switch: int, seeds: int, rules: list[str], every: int) -> None:
    world = env_world(env_id, slip=0.2)
    full = world.transition_matrix().reshape(world.n_cells * 4, world.n_cells)
    width = int((full > 0).sum(1).max())  # K: the most next states of any pair
    q = np.zeros((len(full), width))  # each pair's next-state probabilities, packed
    for pair, row in enumerate(full):
        probs = row[row > 0]
        q[pair, : len(probs)] = probs
    pairs = len(q)
    print(f"{env_id}: {pairs} pairs, K = {width}; pairs in turn until {switch}, then the rule; {seeds} seeds")
    for rule in rules:
        curves = []
        for seed in range(seeds):
            rng = np.random.default_rng(seed)
            counts, tries, curve = np.zeros_like(q), np.zeros(pairs), {}
            score = None
            for step in range(1, total + 1):
                if rule == "turn" or step <= max(switch, pairs):
                    pair = (step - 1) % pairs
                else:
                    if score is None or rule != "known":
                        k = (counts > 0).sum(1)
                        score = (width - k) / (tries + width)
                        if rule == "left":
                            score = score + (k - 1) / (2 * tries)
                        elif rule == "known":
                            score = expected_fall(q, counts, tries)
                    pair = int(np.argmax(score + rng.random(pairs) * 1e-9))  # ties at random
                outcome = rng.choice(width, p=q[pair] / q[pair].sum())
                counts[pair, outcome] += 1
                tries[pair] += 1
                if rule == "known" and score is not None:
                    score[pair] = expected_fall(q[pair : pair + 1], counts[pair : pair + 1], tries[pair : pair + 1])[0]
                if step % every == 0 and step >= switch:
                    curve[step] = (count_kl(q, counts, tries).mean(), (q * (counts == 0)).sum(1).mean())
            curves.append(curve)
        marks = sorted(curves[0])
        kl = " ".join(f"{s // 1000}k {np.mean([c[s][0] for c in curves]):.4f}" for s in marks)
        mass = " ".join(f"{np.mean([c[s][1] for c in curves]):.4f}" for s in marks)
        print(f"  {rule:7s} mean KL: {kl} | unseen mass: {mass}", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    runs = commands.add_parser("runs", help="from finished runs' replays")
    runs.add_argument("roots", nargs="+", help="directories of one explorer's runs (seed_*/) or of one run")
    runs.add_argument("--steps", type=int, nargs="+", default=[14000, 16000, 18000, 20000])
    sampler = commands.add_parser("sample", help="a generative sampler that picks pairs by a rule")
    sampler.add_argument("--env", default="hel_torch/HouseholdExplore-10x10-v0", choices=sorted(ENV_IDS))
    sampler.add_argument("--steps", type=int, default=20000)
    sampler.add_argument("--switch", type=int, default=14000, help="pairs in turn until this step")
    sampler.add_argument("--seeds", type=int, default=4)
    sampler.add_argument("--rules", nargs="+", default=["turn", "left", "unseen", "known"],
                         choices=["turn", "left", "unseen", "known"])  # fmt: skip
    sampler.add_argument("--every", type=int, default=2000)
    args = parser.parse_args()
    if args.command == "runs":
        from_runs(args.roots, sorted(args.steps))
    else:
        sample(args.env, args.steps, args.switch, args.seeds, args.rules, args.every)


if __name__ == "__main__":
    main()
