"""IK engine benchmarks: the paper's Table 1 and an IK-service comparison against a peer.

Table 1: for the wall and window targets, mean score and collision-free rate over 1,000 samples of
the prior, the MACE posterior and the IS posterior, and the tuning time per target.
IK service: per scene, success within 0.1 s and 1 s, time to the first valid solution, error and
distinct solutions, for the prior, for a posterior tuned for the target, and for PyBullet's
`calculateInverseKinematics` restarted from random seeds with the same collision rejection (the way
MoveIt's /compute_ik retries), all in this one process.
"""

from __future__ import annotations

import math
import os
import platform
import statistics
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from mace_ros.bench import write_report
from mace_ros.bench.peers import PyBulletPeer
from mace_ros.bench.scenes import SCENE_NAMES, load_scene
from mace_ros.ik.score import IKScore, TargetConditioned
from mace_ros.ik.solver import SolveOptions, solve
from mace_ros.mace import MaceTuner, TunerConfig
from mace_ros.paths import DEFAULT_PRIOR
from mace_ros.prior.checkpoint import load_prior
from mace_ros.world.collision import CollisionWorld
from mace_ros.world.robot import RobotModel

TOLERANCE = 1e-3


@dataclass(frozen=True)
class BenchSettings:
    tuning: TunerConfig = TunerConfig(n_samples=256, quantile=1 / 16, lr=5e-4, time_budget_s=10.0,
                                      target_success_rate=0.98, target_mean_score=0.96)
    is_tuning: TunerConfig = TunerConfig(n_samples=256, quantile=1 / 16, lr=5e-4, time_budget_s=3.0, objective="is")
    service_tuning: TunerConfig = TunerConfig(n_samples=256, quantile=1 / 16, lr=5e-4, time_budget_s=3.0,
                                              target_success_rate=0.98, target_mean_score=0.96)
    eval_samples: int = 1000
    trials: int = 3  # solves per target and method (different seeds)
    distinct_asked: int = 16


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
        for i, target in enumerate(scene.targets):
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


def _summary(times: list[float], errors: list[float], distinct: list[int]) -> dict:
    ok = [t for t in times if math.isfinite(t)]
    return {
        "success_0.1s": sum(t <= 0.1 for t in ok) / len(times),
        "success_1s": sum(t <= 1.0 for t in ok) / len(times),
        "median_ttf_ms": statistics.median(ok) * 1e3 if ok else math.nan,
        "p95_ttf_ms": float(np.percentile(ok, 95)) * 1e3 if ok else math.nan,
        "median_error_mm": statistics.median(errors) * 1e3 if errors else math.nan,
        "distinct_0.1s": statistics.median(distinct) if distinct else math.nan,
    }


def ik_service(prior, world: CollisionWorld, peer: PyBulletPeer, settings: BenchSettings, scenes=SCENE_NAMES) -> dict:
    out = {}
    options = SolveOptions()
    for name in scenes:
        scene = load_scene(name)
        scene.install(world)
        stats = {m: {"times": [], "errors": [], "distinct": []} for m in ("prior", "posterior", "pybullet")}
        raw = {"prior": [], "posterior": [], "prior_near": [], "posterior_near": [], "tune_s": []}
        rng = np.random.default_rng(0)
        for i, target in enumerate(scene.targets):
            score = IKScore(world.robot, world, target)
            tuned = MaceTuner(settings.service_tuning).tune(TargetConditioned(prior, target), score)
            raw["tune_s"].append(tuned.elapsed_s)
            for label, model in (("prior", TargetConditioned(prior, target)), ("posterior", tuned.model)):
                free, _, near = _raw_quality(model, score, settings.eval_samples, i)
                raw[label].append(free)
                raw[f"{label}_near"].append(near)
            for label, model in (("prior", prior), ("posterior", tuned.model)):
                for trial in range(settings.trials):
                    gen = torch.Generator().manual_seed(1000 * i + trial)
                    fallback = prior if label == "posterior" else None  # as the node solves with a posterior
                    res = solve(target, world, model, n_solutions=1, budget_s=1.0, options=options, generator=gen, fallback=fallback)
                    stats[label]["times"].append(res.time_to_first_s if res.ok else math.nan)
                    stats[label]["errors"] += res.errors.tolist()
                many = solve(target, world, model, n_solutions=settings.distinct_asked, budget_s=0.1, options=options,
                             generator=torch.Generator().manual_seed(i), fallback=prior if label == "posterior" else None)
                stats[label]["distinct"].append(len(many.solutions))
            for trial in range(settings.trials):
                found = peer.solve(target, 1.0, rng, first_only=True)
                stats["pybullet"]["times"].append(found.first_s)
                stats["pybullet"]["errors"] += found.errors
        out[name] = {m: _summary(v["times"], v["errors"], v["distinct"]) for m, v in stats.items()}
        out[name]["raw_valid_prior"] = statistics.mean(raw["prior"])
        out[name]["raw_valid_posterior"] = statistics.mean(raw["posterior"])
        out[name]["raw_near_prior"] = statistics.mean(raw["prior_near"])
        out[name]["raw_near_posterior"] = statistics.mean(raw["posterior_near"])
        out[name]["median_tune_s"] = statistics.median(raw["tune_s"])
        print(f"  ik {name}: prior {out[name]['prior']['success_0.1s']:.2f} @0.1s, posterior "
              f"{out[name]['posterior']['success_0.1s']:.2f}, pybullet {out[name]['pybullet']['success_0.1s']:.2f}")
    return out


def _fmt(v: float, spec: str = ".2f") -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def tables(table1: dict, service: dict) -> str:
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
    lines += ["", "## IK service (valid = collision-free incl. self, within official limits, error <= 1 mm, FCL-verified)", "",
              "| scene | method | success 0.1 s | success 1 s | median ttf ms | p95 ttf ms | median error mm | distinct in 0.1 s |",
              "|---|---|---|---|---|---|---|---|"]
    for name, row in service.items():
        for method in ("prior", "posterior", "pybullet"):
            r = row[method]
            lines.append(
                f"| {name} | {method} | {_fmt(r['success_0.1s'])} | {_fmt(r['success_1s'])} | {_fmt(r['median_ttf_ms'], '.1f')} | "
                f"{_fmt(r['p95_ttf_ms'], '.1f')} | {_fmt(r['median_error_mm'], '.3f')} | {_fmt(r['distinct_0.1s'], '.0f')} |"
            )
    lines += ["", "## Raw samples (1,000 per target), prior vs posterior tuned for the target", "",
              "collision-free: no self or world collision; near: collision-free and within 1 cm of the target.", "",
              "| scene | collision-free prior | posterior | ratio | near prior | posterior | ratio | median tuning s |",
              "|---|---|---|---|---|---|---|---|"]
    for name, row in service.items():
        ratio = row["raw_valid_posterior"] / max(row["raw_valid_prior"], 1e-9)
        near_ratio = row["raw_near_posterior"] / max(row["raw_near_prior"], 1e-9)
        lines.append(f"| {name} | {row['raw_valid_prior']:.3f} | {row['raw_valid_posterior']:.3f} | {ratio:.1f}x | "
                     f"{row['raw_near_prior']:.3f} | {row['raw_near_posterior']:.3f} | {near_ratio:.1f}x | {row['median_tune_s']:.2f} |")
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


def plots(table1: dict, service: dict, out: Path) -> list[str]:
    _bar_chart(out / "table1.png", list(table1),
               {m: [statistics.mean(r[m][0] for r in rows) for rows in table1.values()] for m in ("prior", "mace", "is")},
               "collision-free rate", "Paper Table 1: prior vs posteriors")
    _bar_chart(out / "ik_service.png", list(service),
               {m: [service[s][m]["success_0.1s"] for s in service] for m in ("prior", "posterior", "pybullet")},
               "success within 0.1 s", "IK service per scene")
    return ["table1.png", "ik_service.png"]


def run(checkpoint: str | os.PathLike = DEFAULT_PRIOR, report_dir: str | os.PathLike = "bench/reports", settings: BenchSettings = BenchSettings(),
        threads: int = 2) -> dict:
    torch.set_num_threads(threads)
    robot = RobotModel.from_config()
    prior = load_prior(checkpoint, robot.spec).set_precision("auto")  # as the node runs it
    world = CollisionWorld(robot, padding=0.01)
    peer = PyBulletPeer(world)
    # Warm up: the first optimiser step and first solve pay one-off imports and allocations.
    warm_target = load_scene("free").targets[0]
    MaceTuner(TunerConfig(max_iterations=2)).tune(TargetConditioned(prior, warm_target), IKScore(robot, world, warm_target))
    solve(warm_target, world, prior, budget_s=0.5)
    started = time.perf_counter()
    table1 = paper_table(prior, world, settings)
    service = ik_service(prior, world, peer, settings)
    text = tables(table1, service)
    print(text)
    out = Path(report_dir)
    out.mkdir(parents=True, exist_ok=True)
    images = plots(table1, service, out)
    machine = (f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, {threads} threads, "
               f"prior hidden layers in {str(prior.compute_dtype).removeprefix('torch.')}")
    write_report(
        out, "ik", {"table1": table1, "service": service, "machine": machine},
        f"# IK engine benchmark\n\n`mace-ros bench ik` on {machine}; {time.perf_counter() - started:.0f} s.\n"
        f"MACE: N={settings.tuning.n_samples}, q={settings.tuning.quantile:.4f}, M={settings.tuning.steps_per_iteration}, "
        f"lr={settings.tuning.lr}, early stop at an estimated collision-free rate of {settings.tuning.target_success_rate} "
        f"and mean score {settings.tuning.target_mean_score}, cap {settings.tuning.time_budget_s} s (Table 1) / "
        f"{settings.service_tuning.time_budget_s} s (service). IS: same N, M, lr, {settings.is_tuning.time_budget_s} s.\n\n"
        f"{text}\n\n" + "\n".join(f"![{name}]({name})" for name in images) + "\n"
    )
    return {"table1": table1, "service": service}
