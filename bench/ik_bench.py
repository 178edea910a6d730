"""IK engine benchmarks (no ROS): the paper's Table 1, refinement in contact, and the tuning scores.

- Table 1: for the wall and window goals, mean score and collision-free rate over 1,000 samples of
  the prior, the MACE posterior and the IS posterior (the paper's score), and the tuning time.
- Refinement: per scene, the share of converged candidates that are collision-free on the meshes
  after position-only refinement and after obstacle-aware refinement, from the same prior samples.
- Tuning scores: on the hard scenes, a 3 s tune with the paper's score and with the refined score;
  the share of each posterior's raw samples that become valid answers, and distinct valid answers
  a solve returns in 0.1 s and 0.5 s with that posterior, beside the prior alone.
Through the node, against peers and judged by the oracle: `mace-ros bench scenes`.
"""

from __future__ import annotations

import os
import platform
import statistics
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from bench import write_report
from bench.scenes import SCENE_NAMES, load_scene
from mace_ros.ik.refine import RefineOptions, refine
from mace_ros.ik.score import IKScore, RefinedIKScore, tuning_score
from mace_ros.prior.conditioned import TargetConditioned
from mace_ros.ik.solver import solve
from mace_ros.mace import MaceTuner, TunerConfig
from mace_ros.paths import DEFAULT_PRIOR
from mace_ros.prior.checkpoint import load_prior
from mace_ros.world.collision import CollisionWorld
from mace_ros.world.robot import RobotModel

TOLERANCE = 1e-3


HARD_SCENES = ("side_box", "low_wall", "shelf3", "slot")


@dataclass(frozen=True)
class BenchSettings:
    tuning: TunerConfig = TunerConfig(n_samples=256, quantile=1 / 16, lr=5e-4, time_budget_s=10.0,
                                      target_success_rate=0.98, target_mean_score=0.96)
    is_tuning: TunerConfig = TunerConfig(n_samples=256, quantile=1 / 16, lr=5e-4, time_budget_s=3.0, objective="is")
    score_tuning: TunerConfig = TunerConfig(n_samples=256, quantile=1 / 16, lr=5e-4, time_budget_s=3.0, target_success_rate=0.95)
    eval_samples: int = 1000
    table1_targets: int = 10  # as in the paper
    score_targets: int = 6  # per hard scene
    refine_candidates: int = 64


def _raw_quality(model: TargetConditioned, score: IKScore, n: int, seed: int) -> tuple[float, float, float]:
    """Collision-free rate, mean score and fraction within 1 cm of n raw samples."""
    with torch.no_grad():
        q = model.sample(n, generator=torch.Generator().manual_seed(seed))
    s = score(q)
    return s.valid.float().mean().item(), s.score.mean().item(), (s.valid & (s.error < 0.01)).float().mean().item()


def paper_table(prior, world: CollisionWorld, settings: BenchSettings) -> dict:
    rows = {}
    for name in ("wall", "window"):
        scene = load_scene(name)
        scene.install(world)
        per_target = []
        for i, target in enumerate(scene.targets[: settings.table1_targets]):
            score = IKScore(world.robot, world, target)
            base = TargetConditioned(prior, target)
            entry = {"prior": _raw_quality(base, score, settings.eval_samples, i)}
            for label, config in (("mace", settings.tuning), ("is", settings.is_tuning)):
                result = MaceTuner(config).tune(base, score)
                entry[label] = _raw_quality(result.model, score, settings.eval_samples, i)
                entry[f"{label}_seconds"] = result.elapsed_s
                entry[f"{label}_iterations"] = result.iterations
            per_target.append(entry)
            print(f"  table1 {name} target {i}: prior {entry['prior'][0]:.2f}  mace {entry['mace'][0]:.2f} "
                  f"({entry['mace_seconds']:.1f} s)  is {entry['is'][0]:.2f}")
        rows[name] = per_target
    return rows


def refinement_in_contact(prior, world: CollisionWorld, settings: BenchSettings) -> dict:
    """Per scene: of the converged candidates, the share collision-free on the meshes, position-only vs obstacle-aware."""
    out = {}
    robot = world.robot
    for name in SCENE_NAMES:
        scene = load_scene(name)
        scene.install(world)
        counts = {"blind": [0, 0], "aware": [0, 0]}
        seconds = {"blind": 0.0, "aware": 0.0}
        gen = torch.Generator().manual_seed(0)
        for target in scene.targets:
            q = prior.sample(target, settings.refine_candidates, generator=gen)
            for label, options, extra in (("blind", RefineOptions(iterations=0, polish=12), ()),
                                          ("aware", RefineOptions(), (world.spheres, world.scene.field))):
                start = time.perf_counter()
                refined = refine(robot, q, target, options, *extra)
                seconds[label] += time.perf_counter() - start
                converged = refined.q[refined.error <= TOLERANCE]
                counts[label][0] += len(converged)
                counts[label][1] += int(world.verify(converged).sum()) if len(converged) else 0
        out[name] = {label: {"converged": c, "collision_free": f, "share": f / max(c, 1),
                             "ms_per_batch": 1e3 * seconds[label] / len(scene.targets)} for label, (c, f) in counts.items()}
        print(f"  refine {name}: collision-free share of converged {out[name]['blind']['share']:.2f} -> {out[name]['aware']['share']:.2f}")
    return out


def tuning_scores(prior, world: CollisionWorld, settings: BenchSettings) -> dict:
    """Hard scenes: the paper's score vs the refined score, 3 s tunes, judged by what a solve returns."""
    out = {}
    robot = world.robot
    for name in HARD_SCENES:
        scene = load_scene(name)
        scene.install(world)
        rows = []
        for i, target in enumerate(scene.targets[: settings.score_targets]):
            exact = RefinedIKScore(robot, world, target)
            row = {}
            models = {"prior": None}
            for kind in ("paper", "refined"):
                result = MaceTuner(settings.score_tuning).tune(TargetConditioned(prior, target), tuning_score(kind, robot, world, target))
                models[kind] = result.model
                row[f"{kind}_tune_s"] = result.elapsed_s
            for label, model in models.items():
                with torch.no_grad():
                    q = (model or TargetConditioned(prior, target)).sample(256, generator=torch.Generator().manual_seed(i))
                row[f"{label}_answer_rate"] = exact(q).valid.float().mean().item()
                for budget in (0.1, 0.5):
                    gen = torch.Generator().manual_seed(i)
                    res = solve(target, world, model or prior, 32, budget, generator=gen, fallback=prior if model else None)
                    row[f"{label}_distinct_{budget}"] = len(res.solutions)
            rows.append(row)
        out[name] = {key: statistics.mean(r[key] for r in rows) for key in rows[0]}
        out[name]["targets"] = len(rows)
        print(f"  scores {name}: answer rate prior {out[name]['prior_answer_rate']:.2f}, paper {out[name]['paper_answer_rate']:.2f}, "
              f"refined {out[name]['refined_answer_rate']:.2f}")
    return out


def tables(table1: dict, contact: dict, scores: dict) -> str:
    lines = ["## Paper Table 1 (1,000 samples per target; collision-free rate / mean score)", "",
             "| scene | prior | MACE posterior | IS posterior | MACE tuning s (median) | IS tuning s (median) |",
             "|---|---|---|---|---|---|"]
    for name, rows in table1.items():
        def avg(key, idx):
            return statistics.mean(r[key][idx] for r in rows)
        lines.append(
            f"| {name} | {avg('prior', 0):.3f} / {avg('prior', 1):.3f} | {avg('mace', 0):.3f} / {avg('mace', 1):.3f} | "
            f"{avg('is', 0):.3f} / {avg('is', 1):.3f} | {statistics.median(r['mace_seconds'] for r in rows):.2f} | "
            f"{statistics.median(r['is_seconds'] for r in rows):.2f} |"
        )
    lines += ["", "## Refinement in contact (64 prior samples per certified goal, exact check on the meshes at zero padding)", "",
              "| scene | converged, position-only | collision-free share | converged, obstacle-aware | collision-free share | ms per batch (blind / aware) |",
              "|---|---|---|---|---|---|"]
    for name, row in contact.items():
        b, a = row["blind"], row["aware"]
        lines.append(f"| {name} | {b['converged']} | {b['share']:.2f} | {a['converged']} | {a['share']:.2f} | "
                     f"{b['ms_per_batch']:.1f} / {a['ms_per_batch']:.1f} |")
    lines += ["", "## Tuning scores on the hard scenes (3 s tunes; answer rate = share of 256 raw samples that refine into valid answers)", "",
              "| scene | answer rate prior / paper / refined | distinct in 0.1 s prior / paper / refined | distinct in 0.5 s (cap 32) | tune s paper / refined |",
              "|---|---|---|---|---|"]
    for name, r in scores.items():
        lines.append(
            f"| {name} | {r['prior_answer_rate']:.2f} / {r['paper_answer_rate']:.2f} / {r['refined_answer_rate']:.2f} | "
            f"{r['prior_distinct_0.1']:.1f} / {r['paper_distinct_0.1']:.1f} / {r['refined_distinct_0.1']:.1f} | "
            f"{r['prior_distinct_0.5']:.1f} / {r['paper_distinct_0.5']:.1f} / {r['refined_distinct_0.5']:.1f} | "
            f"{r['paper_tune_s']:.1f} / {r['refined_tune_s']:.1f} |"
        )
    return "\n".join(lines)


def _bar_chart(path: Path, groups: list[str], series: dict[str, list[float]], ylabel: str, title: str) -> None:
    """Grouped bars: one group per scene, one bar per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(max(5, 1.2 * len(groups) + 2), 3.5))
    width = 0.8 / len(series)
    for k, (label, values) in enumerate(series.items()):
        ax.bar(np.arange(len(groups)) + (k - (len(series) - 1) / 2) * width, values, width, label=label)
    ax.set_xticks(range(len(groups)), groups)
    ax.set_ylabel(ylabel)
    ax.set_ylim(0, 1.05)
    ax.legend()
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plots(table1: dict, contact: dict, out: Path) -> list[str]:
    _bar_chart(out / "table1.png", list(table1),
               {m: [statistics.mean(r[m][0] for r in rows) for rows in table1.values()] for m in ("prior", "mace", "is")},
               "collision-free rate", "Paper Table 1: prior vs posteriors")
    _bar_chart(out / "refinement.png", list(contact),
               {label: [contact[s][label]["share"] for s in contact] for label in ("blind", "aware")},
               "collision-free share of converged", "Position-only vs obstacle-aware refinement")
    return ["table1.png", "refinement.png"]


def run(checkpoint: str | os.PathLike = DEFAULT_PRIOR, report_dir: str | os.PathLike = "bench/reports", settings: BenchSettings = BenchSettings(),
        threads: int = 2) -> dict:
    torch.set_num_threads(threads)
    robot = RobotModel.from_config()
    prior = load_prior(checkpoint, robot.spec).set_precision("auto")  # as the node runs it
    world = CollisionWorld(robot)  # the node's default padding: 0
    # Warm up: the first optimiser step and first solve pay one-off imports and allocations.
    warm_target = load_scene("free").targets[0]
    MaceTuner(TunerConfig(max_iterations=2)).tune(TargetConditioned(prior, warm_target), IKScore(robot, world, warm_target))
    solve(warm_target, world, prior, budget_s=0.5)
    started = time.perf_counter()
    table1 = paper_table(prior, world, settings)
    contact = refinement_in_contact(prior, world, settings)
    scores = tuning_scores(prior, world, settings)
    text = tables(table1, contact, scores)
    print(text)
    out = Path(report_dir)
    out.mkdir(parents=True, exist_ok=True)
    images = plots(table1, contact, out)
    machine = (f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, {threads} threads, "
               f"prior hidden layers in {str(prior.compute_dtype).removeprefix('torch.')}")
    write_report(
        out, "ik", {"table1": table1, "refinement": contact, "tuning_scores": scores, "machine": machine},
        f"# IK engine benchmark\n\n`mace-ros bench ik` on {machine}; {time.perf_counter() - started:.0f} s.\n"
        f"MACE: N={settings.tuning.n_samples}, q={settings.tuning.quantile:.4f}, M={settings.tuning.steps_per_iteration}, "
        f"lr={settings.tuning.lr}; Table 1 stops early at an estimated collision-free rate of {settings.tuning.target_success_rate} "
        f"and mean score {settings.tuning.target_mean_score}, cap {settings.tuning.time_budget_s} s; IS: same N, M, lr, "
        f"{settings.is_tuning.time_budget_s} s. Scores: {settings.score_tuning.time_budget_s} s tunes.\n\n"
        f"{text}\n\n" + "\n".join(f"![{name}]({name})" for name in images) + "\n"
    )
    return {"table1": table1, "refinement": contact, "tuning_scores": scores}
