"""The run configuration: every constant of the method, typed, with its default and range.

Loaded once at the edge (``hel-train --config x.yaml key=value ...``) by
:func:`hel_torch.configtools.load_config`; the rest of the code trusts it. Names follow the
paper where it names the quantity (K, N, α, γ, η), with the equation or algorithm line.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, get_args

from hel_torch.configtools import field_range

# The explorers (hel_torch.explorers.explorer.EXPLORERS): Surprise-HEL, the flat surprise explorer and the baselines.
Explorer = Literal["surprise_hel", "surprise_options", "surprise", "count_hel", "ex2", "count", "random", "oracle"]
EXPLORER_NAMES = list(get_args(Explorer))


@dataclass
class EnvConfig:
    id: str = "hel_torch/HouseholdExplore-10x10-v0"
    map_file: str | None = field_range(None, help="a map file to use instead of the id's built-in map")
    slip: float = field_range(0.2, ge=0.0, le=1.0, help="probability of moving perpendicular to the intent")


@dataclass
class ModelConfig:
    features: Literal["onehot", "compact"] = field_range(
        "onehot",
        help="φ of the explorer's linear maps: one-hot (tables) or row ⊕ col ⊕ room one-hots (the model, r_int and "
        "θ_int generalise; the options too with options.features=explorer)",
    )
    lr: float = field_range(
        1.0, gt=0.0, le=1000.0, help="SGD step of the model's log-likelihood (above 1e3 float32 logits overflow)"
    )
    batch_size: int = field_range(32, ge=1, help="replayed transitions per model update (one update per step)")
    prob_floor: float = field_range(1e-12, gt=0.0, lt=1.0, help="log-probabilities are floored at log(prob_floor)")


@dataclass
class IntrinsicConfig:
    """r_int (Eqs. 9–11): start value and the α rule."""

    initial: float = field_range(1.0, gt=0.0, le=1.0, help="r_int of an unvisited pair")
    alpha: float = field_range(0.05, gt=0.0, lt=1.0, help="α of Eq. 11 while r_int > threshold")
    threshold: float = field_range(0.1, gt=0.0, lt=1.0, help="r_int below which α shrinks (Eq. 11)")
    shrink: float = field_range(0.5, gt=0.0, lt=1.0, help="largest fraction of r_int one update may remove")
    floor: float = field_range(1e-6, gt=0.0, lt=1.0, help="lowest r_int read")
    rule: Literal["paper", "visits", "root", "expected", "unseen", "gain"] = field_range(
        "expected",
        help="expected (session 18): Eq. 6 estimated from the pair's experience, the expected KL(Q||P) a model "
        "learned from its k visits keeps, (distinct next states seen) / (2k) (household 10x10, 100 seeds paired "
        "against visits: 0.07-0.10 nats lower from 7k to 12k steps, level from 16k); paper: Eq. 10 with Eq. 11's "
        "alpha (r_int stops falling once m -> 1); visits (sessions 4-17): also r_int <- (1 - decay) r_int at every "
        "visit, so it keeps falling where the model is right; root: the k-th visit keeps sqrt(k/(k+1)) of r_int "
        "instead, so r_int falls as 1/sqrt(visits); unseen: Eq. 6 as the chance that the next visit shows a next "
        "state never seen from the pair, (K - distinct seen) / (visits + K) (K: intrinsic.support); gain: the "
        "information the next visit brings, what it takes off expected's (K - 1)/(2k): (K - 1)/(2k(k + 1)) "
        "(session 22, 25 seeds paired against expected: -0.09 at 7k, not clear, +0.0075 [+0.0003, +0.0152] at 20k)",
    )
    support: Literal["pair", "pooled", "capped"] = field_range(
        "capped",
        help="K of rules expected and unseen, the next states a pair can have: pair (sessions 18-20), one more than "
        "the pair itself has shown; pooled, the most distinct next states any pair of the run has shown; capped "
        "(session 21), the smaller of both, so expected pays min(k^, K_run - 1) / (2k) (paired against pair: 10x10, "
        "100 seeds, level to 10k and -0.0055 nats at 20k; 20x20, 10 seeds, lower from 5k, -0.095 at 7k; DeadEnds, "
        "20 seeds, lower at every step)",
    )
    covered_rule: Literal["same", "unseen", "left"] = field_range(
        "left",
        help="r_int once the run has tried every pair of its world (until then, the rule): left (session 23), the "
        "surprise the pair has left in its two parts, the chance that the next visit shows a next state never seen, "
        "(K - distinct seen) / (visits + K) with K pooled over the run, plus the error of the estimate over the ones "
        "seen, (distinct seen - 1) / (2 visits); unseen, the chance alone (session 22, 25 seeds paired: +0.012 "
        "[+0.006, +0.018] at 14k, -0.004 [-0.011, +0.005] at 20k); same, the rule throughout (sessions 4-22). With "
        "the plan's doubt kept (planning.covered_doubt) the reading hardly matters: the doubt decides where to go; "
        "without it left is what makes r_int right (household 10x10, 25 seeds paired against same with the doubt: "
        "-0.0165 [-0.0226, -0.0103] at 20k; same without the doubt +0.025). Read by the rules that set r_int from "
        "counts (expected, unseen, gain); the stepping rules (paper, visits, root) keep their own throughout",
    )
    prior_counts: float = field_range(
        0.0,
        ge=0.0,
        help="α of rule=expected: r_int is the expected KL of the estimate with α pseudo-counts on each of K next "
        "states, (K - 1) / (2 (visits + α K)); 0: the maximum-likelihood estimate, (K - 1) / (2 visits)",
    )
    decay: float = field_range(
        0.5, ge=0.0, lt=1.0, help="δ of rule=visits: the share of r_int one visit removes (0.5: session 9 sweep)"
    )


@dataclass
class PlanningConfig:
    """Exploration values θ_int by gradient value iteration (Alg. 2, lines 11–18)."""

    gamma: float = field_range(0.99, gt=0.0, lt=1.0, help="discount γ")
    every: int = field_range(100, ge=1, help="K: re-plan the exploration policy every K steps (Alg. 1 l. 12)")
    iterations: int = field_range(
        15, ge=1, help="N: value-iteration sweeps per re-plan (Alg. 2 l. 12), warm-started from the last plan"
    )
    lr: float = field_range(1.0, gt=0.0, le=1.0, help="step of the value update (Alg. 2 l. 14)")
    optimistic: bool = field_range(
        True, help="θ_int^0 gives every state the value of r_int = initial forever, initial/(1-γ)"
    )
    trust_visits: float = field_range(
        3.0,
        ge=0.0,
        help="κ: the plan trusts the model of a pair tried n times by n/(n + κ) and sends the rest of its mass to "
        "the optimistic value initial/(1-γ), so that a pair seen once or twice is tried again (0: trust it fully, "
        "the reading before this setting; 3 measured best of 0.1, 1, 3, 10 for both surprise_hel and count)",
    )
    covered_doubt: bool = field_range(
        False,
        help="whether the plan keeps doubting little-tried pairs (trust_visits) once the run has tried every pair. "
        "false (session 23): from then on it trusts the model of every pair, so the exploration reward alone says "
        "where to go; with the doubt, kappa/(n + kappa) V_opt outweighs any r_int <= 1 by 25x or more up to 9 tries "
        "and every explorer's late steps go by its tries alone (household 10x10, 25 seeds paired: Surprise-HEL with "
        "intrinsic.covered_rule=left -0.0165 [-0.0226, -0.0103] nats at 20k; count +0.004 [-0.004, +0.014]). "
        "true: sessions 5-22",
    )
    doubt_value: Literal["initial", "reward"] = field_range(
        "initial",
        help="what the plan gives the share κ/(n + κ) of a pair's next state it doubts: initial: V_opt = "
        "initial/(1-γ), the value of θ_int^0 (any pair's doubt outweighs rewards <= 1 by up to 100x late in a run); "
        "reward: the pair's own r_int forever, r_int(s, a)/(1-γ) (the same V_opt for an untried pair; a pair the "
        "model knows doubts in proportion to what r_int says it still has to learn; household 10x10, 25 seeds paired: "
        "Surprise-HEL's KL +0.65 at 10k and +0.10 at 20k, count's -0.16 at 10k and +0.019 at 20k, so not the default)",
    )
    covered_plan: Literal["values", "nearest"] = field_range(
        "nearest",
        help="what the greedy choice of an explorer that plans follows once its run has tried every pair. nearest "
        "(session 34's default; our addition, the paper is silent): the way to the pair best worth its distance, "
        "Q_n(s, a) = max(r(s, a), γ Σ_s' Q̂(s'|s, a) V_n(s')), V_n(x) = max_c γ^d(x, c) max_a r(c, a), d the fewest "
        "moves the run's experience knows from x to c and r read at each step: a try is weighed against the steps to "
        "it, not summed along a route (25 seeds paired, KL at 20k: Surprise-HEL -0.008 household 10x10, -0.049 "
        "DeadEnds; count -0.010 / -0.058; flat surprise -0.003 / -0.060). Such a run decides by Q_n alone: since "
        "session 35 its Q_int, option values, decision backup and plans are computed no more (planning/residual stops "
        "being logged). values: the plan of Alg. 2 (Q_int: a route's discounted sum of r_int), sessions 23-33",
    )
    walk_gamma: float | None = field_range(
        None,
        gt=0.0,
        lt=1.0,
        help="the discount of the late walk's distances (planning.covered_plan=nearest; our addition): Q_n and V_n "
        "weigh a pair d moves away by walk_gamma^d; null (default): planning.gamma. Surprise-HEL, household 10x10, 25 "
        "seeds paired against null (0.99), KL: 0.9 +0.016 at 13k-14k (clear at 12k-17k), 0.97 +0.004 at 12k-13k "
        "(clear) and level after, 0.995 and 0.999 +0.002-0.003 at 12k (clear) and level after: the walk's reach at "
        "gamma is the best of these",
    )
    decision_backup: bool = field_range(
        True,
        help="at each decision the value of the robot's cell is backed up, V(s) <- max over its choices of Q_int with "
        "the rewards and tries of now (real-time DP: one backup where the robot is, between the plans every K steps), "
        "so a pair the stale plan valued (a wall bumped for its slips, a two-cell cycle) loses its pull as it is "
        "tried, not at the next plan. Household 10x10, 100 seeds: Surprise-HEL's KL at 20k -0.022 [-0.039, -0.007] "
        "paired, count and flat surprise level, the most-tried pair of a Surprise-HEL run 47 -> 20 tries; false: "
        "before session 16",
    )
    stall_frontier: bool = field_range(
        True,
        help="while the explorer is stuck (options.stall_steps steps without a pair tried for the first time) its "
        "greedy choice walks the known pairs to the nearest untried one (a plan of its own: V_f = discounted chance "
        "of reaching an untried pair), not among the little-tried pairs its doubt keeps near-optimistic; false: "
        "the greedy plan throughout",
    )
    stall_below: int = field_range(
        0,
        ge=0,
        help="what the frontier plan of a stuck explorer (planning.stall_frontier) walks to once no untried pair is "
        "left where it has been: the nearest pair tried at most this many times (0: none, the greedy plan decides). "
        "2 ended household 10x10 seed 14's trap (three slips at a doorway hid a room for 15k steps) but cost the "
        "other seeds 0.04-0.08 nats of KL at 20k (25 seeds): walking to them allocates worse than the greedy plan",
    )
    stall_fewest: bool = field_range(
        False,
        help="while cells never visited remain and every pair where it has been is tried, the frontier plan of a "
        "stuck explorer walks to the nearest of the least-tried pairs there (a pair whose few tries all slipped may "
        "be the one way into a room; once every cell is visited, planning.stall_below decides). Off: on 50 seeds "
        "of household 10x10 it freed both trapped Surprise-HEL seeds (KL at 20k 1.64 -> 1.14, 1.59 -> 1.13) but "
        "7 of the 8 other seeds where it fired ended about 0.04 nats worse (docs/results, session 15); "
        "planning.stall_border (on by default since session 17) keeps this walk to the cells next to one never visited",
    )
    stall_border: bool = field_range(
        True,
        help="the frontier plan's walk while cells never visited remain and every pair where it has been is tried "
        "(planning.stall_fewest's), restricted to the cells next to one never visited on the grid: the least-tried "
        "pairs there, the only ones that can lead to it. It reads the world's floor plan (which cells neighbour "
        "which; walls are not cells, so these are where a move can lead), as the areas of Alg. 2 line 4 read its "
        "rooms and doorways; count and the other planners get it too (a doorway's one try slipped: the room "
        "behind stayed hidden for 11,500 steps on DeadEnds Surprise-HEL seed 13). It implies the walk, with or "
        "without stall_fewest. Default since session 17 (with "
        "stall_unreachable; DeadEnds, 20 seeds: Surprise-HEL's KL at 20k 1.425 -> 1.216, count's 1.293 -> 1.199, "
        "every cell visited on every seed; household 10x10 level, docs/results); false: before",
    )
    stall_unreachable: bool = field_range(
        True,
        help="where the robot of a stuck explorer cannot reach any pair its frontier plan walks to by the moves it "
        "has seen (the few tries of the way back all slipped: DeadEnds Surprise-HEL seed 15 stayed out of the room "
        "it started in for 9,500 steps), the plan walks to the least-tried pairs of the cells that reach none, the "
        "robot's among them (one of them is the way out) — with planning.stall_border only those aimed at a cell "
        "outside them (since session 35: DeadEnds seed 27 evened out the tries of 339 cells from step 5,524 to "
        "12k-14k before its one way out got a 4th try); false: the greedy plan decides there (before session 17)",
    )


@dataclass
class OptionsConfig:
    """Options (SPEC items 4, 6–8): discovered and learned by every agent except the flat ``surprise``."""

    every: int = field_range(1000, ge=1, help="T: update intra-option policies and option models every T steps")
    iterations: int = field_range(
        300,
        ge=1,
        help="cap on the value-iteration sweeps of an intra-option policy per update (warm-started); it stops "
        "earlier once the largest change of V_o is at most options.value_tolerance",
    )
    value_tolerance: float = field_range(
        1e-4,
        ge=0.0,
        help="intra-option value iteration stops when max |backup - V_o| over I^o is at most this (V_o <= 1, the "
        "goal's value, so it is relative to the largest entry); 0 runs all options.iterations sweeps",
    )
    model_iterations: int = field_range(
        300,
        ge=1,
        help="cap on the TD sweeps of an option's model (Eqs. 19-20) per update (warm-started from the last "
        "update; options.model_solver=td); it stops earlier once the TD residual is at most options.model_tolerance",
    )
    model_tolerance: float = field_range(
        1e-4,
        ge=0.0,
        help="the TD sweeps of U^o and P^o stop when max |target - current| over the option's acting states, "
        "divided by the largest |target| entry, is at most this, for both; 0 runs all options.model_iterations "
        "(options.model_solver=lstd solves where the residual is above it, and always with 0)",
    )
    # "explorer" is issue 13's reading (the options on the explorer's features); it is not the default
    # because it does not work yet: in the default 10x10 run with model.features=compact, at 40k steps
    # the options' TD had diverged (U^o φ(s) 2.5e4 before the clip, step ratios in the thousands) and capped
    # executions took 8,000 of the first 10,000 steps (400 with tables); on household_2x2 in the true
    # model it plans policies within 1% of the optimal option's steps, P^o within 1%, but U^o is not
    # expressible by the features (relative L1 error 1.16-1.47; README, "Checking the options").
    features: Literal["tables", "explorer"] = field_range(
        "tables",
        help="φ of the options' U^o, P^o and θ_o over their local cells: tables (one-hot), or the explorer's "
        "model.features (compact: linear maps of row ⊕ col ⊕ room; experimental, see config.py)",
    )
    model_learning: Literal["replayed", "simulated"] = field_range(
        "replayed",
        help="what the TD of U^o and P^o backs up: replayed, every transition of the whole replay (s, a, s') with "
        "a = pi_o(s) (intra-option, off-policy), the model only where the replay has none; simulated, the expected "
        "successors of the option's policy in the learned model (§4.4 'with simulation'). Inner-option calls use "
        "the inner model either way. replayed is the default: at 20k steps and the same update time, where options may "
        "start its P^o is 3x and its E[gamma^k] 4-5x closer to the true ones, U^o 1.3x (household 10x10, 5 seeds; "
        "2-6x on 2x2; benchmarks/compare_option_learning.py); the model's backups lose ~2% of the mass a step",
    )
    model_solver: Literal["td", "lstd"] = field_range(
        "td",
        help="how U^o and P^o reach the fixed point of their TD (Eqs. 19-20) under the option's policy at each "
        "update: td (the default), the paper's semi-gradient TD steps (η = options.lr), swept warm-started until the "
        "residual is at most options.model_tolerance; lstd (least-squares TD, session 28), where the residual of the "
        "tables is above the tolerance, the fixed point solved at once by a sparse LU (exact to rounding; compact "
        "option features, options.features=explorer, are swept as with td: their clipped targets are not a linear "
        "system). Surprise-HEL's runs were the same to the bit with either in every metric but the residuals "
        "(household 10x10 25 seeds, DeadEnds 20, 20x20 10), lstd 1.4x faster on 20x20; count's were not (ties "
        "between options and primitives; 100 seeds paired: KL +0.054 [+0.014, +0.098] at 10k, level late), so "
        "not the default",
    )
    lr: float = field_range(
        1.0, gt=0.0, le=1.0, help="η of the option TD updates (Eqs. 19-20; options.model_solver=td) and of θ_o"
    )
    min_value: float = field_range(
        0.05, ge=0.0, lt=1.0, help="an option starts only where its value V_o (discounted success) is at least this"
    )
    stop_where_lost: bool = field_range(
        True, help="an option also ends (hands the decision back) where V_o < min_value, instead of acting there"
    )
    trust_visits: float = field_range(
        0.0,
        ge=0.0,
        help="κ: intra-option planning weighs a pair's model by n/(n + κ), n its tries, so that skills do not count "
        "on pairs seen once (0 trusts the model fully: with model_learning=replayed the policies are planned in the "
        "replay's own frequencies; a doubt compounds along a route: with 1 the options of a 50k-step run took a "
        "median 11 percent more steps than the optimal ones, against 2.7 with 0)",
    )
    hope_visits: float = field_range(
        1.0,
        ge=0.0,
        help="κ_h: with options.untried_hope, a primitive tried n times at a state of I^o also hopes, with the weight "
        "κ_h/(n + κ_h): its value is Q + κ_h/(n + κ_h) max(0, hope - Q), Q its backup in the replayed frequencies, "
        "so one slipped try does not make the direct move worthless (household 10x10, the count-driven hierarchy's "
        "seed 43 at κ_h = 0: door option D9's one try of the direct move into its goal had slipped, its policy took "
        "a move that had once slipped in and cycled for 400 steps, re-plans adding data on the cycle only); 0: only "
        "untried pairs hope. κ_h = 1 on household 10x10, 25 seeds each paired against 0 at 20k: Surprise-HEL "
        "+0.003 [-0.002, +0.008], count +0.003 [+0.000, +0.009], the count-driven hierarchy -0.004 [-0.011, +0.003], "
        "no capped step (session 30); the default from session 31",
    )
    untried_hope: float = field_range(
        0.9,
        ge=0.0,
        le=1.0,
        help="h: intra-option planning (Alg. 2 l. 20-29) values a primitive never taken at a state of I^o at least "
        "h * gamma * the best V_o among the cells that state was seen to lead to by any move (a move not yet tried "
        "may lead wherever the state's other moves and slips have led), not only by the transition model's guess "
        "(for an untrained one-hot pair worth almost nothing), so a skill whose known way hangs on lucky slips "
        "tries the direct move; V_o and the policy are planned so, U^o and P^o learn what the policy does. 0: off "
        "(before session 14; 0.5 left Surprise-HEL as with 0). 0.9: household 10x10, 100 seeds of every explorer, one "
        "random seed with an execution cut by the cap (400 steps; 14 random seeds above 0.5 percent without), "
        "count's 20x20 seeds 17 and 20 none (400 each without); KL level or better (25 seeds, paired)",
    )
    call_within: float = field_range(
        0.01,
        ge=0.0,
        lt=1.0,
        help="an option's policy calls an inner option instead of the best primitive where the call is worth at "
        "least (1 - this) of the best choice (§4.4 step 5; in an exact model a call is never worth more)",
    )
    successors: int = field_range(
        6,
        ge=1,
        help="most likely successors kept in an option's simulated backups (a one-hot model's: of the next cells each "
        "pair has shown; the rest of its mass is spread evenly over every other cell and none of it is kept)",
    )
    radius: int = field_range(6, ge=1, help="initiation set on a map without rooms: cells within this distance")
    area_radius: int = field_range(3, ge=0, help="the area around a goal or the robot: cells within this distance")
    area_rooms: bool = field_range(
        True,
        help="the area keeps to the rooms of its centre (its room, or a doorway's two) and their doorways: a cell "
        "across a wall is as far as the way round through a door, and counting the next room's unknown cells made the "
        "override send the robot to the same goal again and again (household 10x10 seed 34: 1,637 trips of g4, 345 "
        "cells visited in 20k steps); false: every cell within options.area_radius (maps without rooms always)",
    )
    area_measure: Literal["untried", "reward", "kl", "surprise"] = field_range(
        "untried",
        help="how an area's surprise is measured (Alg. 2 l. 4): the share of its pairs the model was never trained "
        "on, or its mean r_int (both exact), or over a replay sample the sampled KL(Q||P) or -log P",
    )
    known_below: float = field_range(
        0.0,
        ge=0.0,
        help="an area whose surprise (options.area_measure) is at most this is known: the override never sends the "
        "robot there",
    )
    area_samples: int = field_range(2048, ge=1, help="replayed transitions that measure each area's surprise")
    override_rank: Literal["surprise", "per_step"] = field_range(
        "surprise",
        help="which candidate the override sends the robot to (Alg. 2 l. 4): surprise, the one whose goal area the "
        "model knows worst (the paper); per_step, the one whose area holds the most surprise per step of the trip "
        "there (the area's surprise times its cells over the steps the option's value expects from the robot's "
        "cell, log V_o / log gamma): a near area with a little less to learn before a far one. Either way it is sent "
        "only where its area is more surprising than the current choice's. per_step measured paired against surprise "
        "(session 27): household 10x10 (25 seeds) and DeadEnds (20) level at every step; household 20x20 (10 seeds) "
        "behind at 33 of 40 logged steps, +0.053 nats at 10k, clear at 7k and 24k-29k, 132 fewer cells visited at 10k: "
        "far areas the near ones outweigh are what a large map needs",
    )
    in_greedy: bool = field_range(
        True,
        help="the greedy choice (Alg. 2 l. 2) and the exploration plan weigh the available options beside the "
        "primitives (the paper); false: over primitives only, so options run only when the override sends them",
    )
    greedy_ties: Literal["exact", "primitives", "options"] = field_range(
        "exact",
        help="how the greedy choice (Alg. 2 l. 2) weighs the best option against the best primitive: exact, the "
        "larger Q as computed (sessions 1-29): where every choice is at the optimistic bound initial/(1 - gamma), "
        "the float32 rounding of each sum then decides; primitives, the option only where it is better by more "
        "than greedy_tie_tolerance; options, the option wherever it is no worse by more than that",
    )
    near_tie_share: float = field_range(
        0.0,
        ge=0.0,
        help="within each group of the greedy choice (the primitives; the options; all with greedy_ties=exact) "
        "a Q within this share of the group's best |Q| is tied with it and the tie-break draw decides (0: only equal "
        "floats tie, so at the optimistic bound the float32 rounding of the plan's sums decides: they hold the option "
        "models' last digits, which differ from one solver to another)",
    )
    greedy_tie_tolerance: float = field_range(
        1e-5,
        ge=0.0,
        help="greedy_ties primitives and options: the share of |Q| of the best primitive within which an option "
        "and it are tied (1e-5: 0.001 at the bound 100, about 130 float32 steps; the float32 sum of an option's "
        "value over its local cells lands up to 10 steps off it, a pair tried once 0.002 below it)",
    )
    route_reward: Literal["mean", "policy"] = field_range(
        "mean",
        help="r_o(s) in an option's value r_o^T U^o phi(s) (SPEC item 5): mean, the exploration reward r(s, .) "
        "averaged over the four actions (SPEC); policy, r(s, a) of the primitive a the option takes at s (through "
        "the inner options it calls): the reward its route collects, as UOM's r^pi(s) = r(s, pi(s))",
    )
    stall_steps: int = field_range(
        200,
        ge=0,
        help="after this many steps in which no pair was tried for the first time, the override may send the robot "
        "again to areas its trips have measured (the greedy plan is stuck); 0: never",
    )
    max_steps: int = field_range(400, ge=1, help="an option still running after this many steps is stopped")
    overrun: float = field_range(
        0.0,
        ge=0.0,
        help="an execution is also stopped (the decision handed back) once it has taken this many times the steps "
        "its option's value expects from where it started, log V_o(s0) / log γ, and at least options.overrun_min "
        "(0, the default: only options.max_steps; 3 cut 48-64 steps a seed of executions that would have finished)",
    )
    overrun_min: int = field_range(
        10, ge=1, help="the fewest steps options.overrun and options.replan_overrun allow an execution"
    )
    replan_overrun: float = field_range(
        3.0,
        ge=0.0,
        help="an execution still running after this many times the steps its option's value expects from where it "
        "started (at least options.overrun_min) re-plans the options it runs on the current replay and goes on, "
        "and re-plans again each time it has run twice as long: a policy planned on one sampled slip of a pair can "
        "cycle between cells it believes lead on, and the steps of the cycle are what refutes it (household 10x10 "
        "seed 46: 800 steps cut by options.max_steps; count_hel seed 93: one re-plan came too early, 400); 0: never",
    )
    replan_inner: bool = field_range(
        True,
        help="an inner option called by a running one (call-and-return) counts its own steps against its own "
        "expected length for options.replan_overrun and replan_again, as the outermost does (20x20 random seed 7: "
        "inner D6 cycled between two cells to options.max_steps while its caller's next re-plan was 30 steps "
        "away; with it, no capped step). Household 10x10, 25 seeds: Surprise-HEL's KL level (-0.001 [-0.005, "
        "+0.005] at 20k, 12 seeds changed), random's -0.086 [-0.212, +0.035]; false: only the outermost "
        "execution's steps re-plan (before session 19)",
    )
    replan_again: float = field_range(
        1.0,
        ge=0.0,
        help="after its first re-plan (options.replan_overrun) an execution still running re-plans again each time it "
        "has run this many more times the steps its option's value expects (at least options.overrun_min): a re-plan "
        "can mend one cycle of a policy planned on few samples and leave the next (household 10x10 random seed 39: "
        "re-planned at 237 steps, it cycled on until options.max_steps cut it at 400, its next re-plan due at 474); "
        "0: each time it has run twice as long (before session 16)",
    )


@dataclass
class CountConfig:
    """The count baseline's bonus (agent ``count``)."""

    beta: float = field_range(1.0, gt=0.0, le=1.0, help="β of the bonus β/sqrt(n(s, a)); an untried pair gets β")


@dataclass
class Ex2Config:
    """The EX2 baseline's exemplar discriminator (agent ``ex2``; Fu et al. 2017)."""

    hidden: int = field_range(32, ge=1, help="width of the discriminator's encoder and head")
    lr: float = field_range(0.01, gt=0.0, help="Adam step of the discriminator")
    batch_size: int = field_range(
        128, ge=1, help="exemplars per discriminator step (each with a positive and a negative)"
    )
    updates: int = field_range(20, ge=1, help="discriminator steps per fit")
    every: int = field_range(100, ge=1, help="fit the discriminator and refresh the bonus every this many steps")
    exemplars: Literal["replayed", "recent"] = field_range(
        "replayed",
        help="where exemplars x* come from: uniform over the distinct states the replay holds (every state the "
        "bonus is read at gets trained), or the last ex2.window visited states (EX2's online form)",
    )
    window: int = field_range(1000, ge=1, help="with ex2.exemplars=recent: how many most recent states")


@dataclass
class ReplayConfig:
    capacity: int = field_range(100_000, ge=1, help="transitions kept; the oldest are overwritten")


@dataclass
class EvalConfig:
    every: int = field_range(1000, ge=1, help="M: evaluate and log every M steps")
    samples_per_pair: int = field_range(4, ge=1, help="evaluation draws from Q per state-action pair")
    seed: int = field_range(12345, ge=0, help="seed of the evaluation set (shared by all runs)")
    images: bool = field_range(True, help="draw visit counts, r_int and surprise on the map")
    image_every: int = field_range(1000, ge=1, help="draw the map pictures every this many steps, and at the end")


@dataclass
class RunConfig:
    total_steps: int = field_range(20_000, ge=1, help="environment steps of the run")
    checkpoint_every: int = field_range(5_000, ge=1, help="C: write a checkpoint every C steps")
    keep_checkpoint: bool = field_range(
        True,
        help="keep checkpoint.pt once the run has ended (hel-check-options and hel-plan read it: written after "
        "final_metrics.json); false writes none at the end and deletes the last one (a household 20x20 checkpoint "
        "is about 390 MB: 100 seeds of a sweep would not fit on most disks)",
    )
    out_dir: str = "runs"
    threads: int = field_range(1, ge=1, help="torch intra-op threads")
    progress: bool = True


@dataclass
class TrainConfig:
    agent: Explorer = "surprise"
    seed: int = field_range(0, ge=0)
    env: EnvConfig = field(default_factory=EnvConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    intrinsic: IntrinsicConfig = field(default_factory=IntrinsicConfig)
    planning: PlanningConfig = field(default_factory=PlanningConfig)
    options: OptionsConfig = field(default_factory=OptionsConfig)
    count: CountConfig = field(default_factory=CountConfig)
    ex2: Ex2Config = field(default_factory=Ex2Config)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    run: RunConfig = field(default_factory=RunConfig)
