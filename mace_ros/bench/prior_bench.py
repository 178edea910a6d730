"""Quality and speed of an IK prior on held-out targets (issue 'core' targets).

Held-out targets are tip positions of random self-collision-free configurations drawn with a seed
the training data never used.
"""

from __future__ import annotations

import os
import platform
import statistics
import time
from pathlib import Path

import torch

from mace_ros.bench import write_report
from mace_ros.paths import DEFAULT_PRIOR
from mace_ros.prior.checkpoint import load_prior
from mace_ros.prior.dataset import generate
from mace_ros.world.collision import CollisionWorld
from mace_ros.world.robot import RobotModel

TARGETS = {
    "single-sample median tip error": ("<= 4 cm", lambda r: r["single_median_error_m"] <= 0.04),
    "best-of-256 median tip error": ("<= 5 mm", lambda r: r["best256_median_error_m"] <= 0.005),
    "samples free of self-collision": (">= 97 %", lambda r: r["self_collision_free"] >= 0.97),
    "samples within official limits": ("100 %", lambda r: r["within_limits"] == 1.0),
    "sample 1,024 configurations": ("<= 15 ms", lambda r: r["sample_1024_ms"] <= 15),
    "Adam step on log_prob of 64": ("<= 5 ms", lambda r: r["adam_step_64_ms"] <= 5),
}


def _median_ms(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times) * 1e3


def measure(checkpoint: str | os.PathLike = DEFAULT_PRIOR, n_targets: int = 1000, seed: int = 987_654, threads: int = 2) -> dict:
    torch.set_num_threads(threads)
    robot = RobotModel.from_config()
    prior = load_prior(checkpoint, robot.spec)
    held_out = generate(n_targets, seed=seed, progress=False)
    targets = torch.from_numpy(held_out.tip)
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        single = prior.sample(targets, 1, generator=gen)[:, 0]
        single_err = (robot.tip_position(single) - targets).norm(dim=1)
        best = []
        in_limits = []
        for chunk in targets.split(100):
            q = prior.sample(chunk, 256, generator=gen)
            err = (robot.tip_position(q.reshape(-1, robot.dof)).view(len(chunk), 256, 3) - chunk[:, None]).norm(dim=2)
            best.append(err.min(dim=1).values)
            in_limits.append(robot.within_limits(q.reshape(-1, robot.dof)))
        best_err = torch.cat(best)
        within = torch.cat(in_limits).float().mean().item()
        # Self-collision on the official meshes, by the exact check (FCL on the triangles, SRDF pairs).
        world = CollisionWorld(robot, padding=0.0)
        checked = prior.sample(targets, 10, generator=gen).reshape(-1, robot.dof)
        self_free = float(world.verify(checked, include_world=False).mean())
        world.close()

    timings = {}
    for precision in ("float32", "bfloat16"):
        model = prior.copy().set_precision(precision)
        timings[f"sample_1024_ms_{precision}"] = _median_ms(lambda: model.sample(targets[0], 1024), 30)
        tuned = model.train()
        optimizer = torch.optim.Adam(tuned.parameters(), lr=1e-5, fused=True)
        batch = single[:64]

        def adam_step() -> None:
            optimizer.zero_grad(set_to_none=True)
            (-tuned.log_prob(batch, targets[:64]).mean()).backward()
            optimizer.step()

        timings[f"adam_step_64_ms_{precision}"] = _median_ms(adam_step, 30)
        with torch.no_grad():
            k = min(200, len(targets))
            q = model.sample(targets[:k], 256, generator=torch.Generator().manual_seed(seed))
            err = (robot.tip_position(q.reshape(-1, robot.dof)).view(k, 256, 3) - targets[:k, None]).norm(dim=2)
            timings[f"best256_median_error_m_{precision}_200"] = err.min(dim=1).values.median().item()
    return {
        "checkpoint": str(checkpoint),
        "n_targets": n_targets,
        "single_median_error_m": single_err.median().item(),
        "single_mean_error_m": single_err.mean().item(),
        "best256_median_error_m": best_err.median().item(),
        "best256_p90_error_m": best_err.quantile(0.9).item(),
        "self_collision_free": self_free,
        "within_limits": within,
        **timings,
        "sample_1024_ms": min(timings["sample_1024_ms_float32"], timings["sample_1024_ms_bfloat16"]),
        "adam_step_64_ms": min(timings["adam_step_64_ms_float32"], timings["adam_step_64_ms_bfloat16"]),
        "threads": threads,
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}",
        "training": prior.metadata.get("training", {}).get("data", {}).get("n"),
    }


def table(result: dict) -> str:
    values = {
        "single-sample median tip error": f"{result['single_median_error_m'] * 100:.2f} cm",
        "best-of-256 median tip error": f"{result['best256_median_error_m'] * 1000:.2f} mm",
        "samples free of self-collision": f"{result['self_collision_free'] * 100:.1f} %",
        "samples within official limits": f"{result['within_limits'] * 100:.1f} %",
        "sample 1,024 configurations": f"{result['sample_1024_ms_float32']:.1f} ms fp32 / {result['sample_1024_ms_bfloat16']:.1f} ms bf16",
        "Adam step on log_prob of 64": f"{result['adam_step_64_ms_float32']:.1f} ms fp32 / {result['adam_step_64_ms_bfloat16']:.1f} ms bf16",
    }
    lines = ["| metric | measured | target | met |", "|---|---|---|---|"]
    for name, (goal, check) in TARGETS.items():
        lines.append(f"| {name} | {values[name]} | {goal} | {'yes' if check(result) else 'NO'} |")
    return "\n".join(lines)


def run(checkpoint: str | os.PathLike = DEFAULT_PRIOR, report_dir: str | os.PathLike = "bench/reports", n_targets: int = 1000) -> dict:
    result = measure(checkpoint, n_targets)
    text = table(result)
    print(text)
    write_report(
        report_dir, "prior", result,
        f"# Prior benchmark\n\n`mace-ros bench prior` on {result['machine']}, {result['threads']} threads, "
        f"{n_targets} held-out targets.\n\n{text}\n\nbest-of-256 p90 error: {result['best256_p90_error_m'] * 1000:.2f} mm; "
        f"single-sample mean error: {result['single_mean_error_m'] * 100:.2f} cm. Quality rows use float32; "
        f"with bfloat16 hidden layers the best-of-256 median error on the first 200 targets is "
        f"{result['best256_median_error_m_bfloat16_200'] * 1000:.2f} mm (float32: {result['best256_median_error_m_float32_200'] * 1000:.2f} mm). "
        f"'met' uses the faster precision.\n"
    )
    return result


def write_model_card(checkpoint: str | os.PathLike, result: dict, command: str) -> Path:
    """`<checkpoint>.md`: how the prior was made and what `mace-ros bench prior` measured on it."""
    payload = load_prior(checkpoint).metadata
    training, data = payload["training"], payload["training"]["data"]
    config = training["config"]
    history = "\n".join(
        f"| {h['epoch']} | {h['train_nll']:.4f} | {h['val_nll']:.4f} | {h['seconds'] / 60:.1f} |" for h in training["history"]
    )
    card = f"""# Panda IK prior — model card

The autoregressive IK prior of MACE (Krupnik et al., CoRL 2023, appendix B): joint *i* of the Panda
from a 2-component 1-D Gaussian mixture, truncated to the official limits, whose parameters come from
a 5 x 200 LeakyReLU net fed the target position of `{payload['robot']['tip_link']}` (in
`{payload['robot']['base_link']}`) and joints 1..i-1. {sum(v.numel() for v in load_prior(checkpoint).parameters()):,} parameters.

## How it was made
```bash
mace-ros gen-data --n {data['n']} --seed {data['seed']} --out data/panda_{data['n'] // 1_000_000}m.npz
{command}
```
- data: {data['n']:,} uniform random configurations within the official limits, free of self-collision
  (the 20 checked pairs of `config/panda.yaml`, fingers open), PyBullet; generated in {data['seconds']:.0f} s
  on {data['workers']} workers; {training['n_train']:,} train / {training['n_val']:,} validation.
- training: Adam, lr {config['lr']} with warm-up and cosine decay over {config['epochs']} epochs, batch
  {config['batch_size']}, seed {config['seed']}, {training['epochs_done']} epochs done in
  {training['seconds'] / 60:.1f} min wall time on 2 CPU cores{' (stopped at the --max-minutes limit)' if training['stopped_early'] else ''}.

| epoch | train NLL | val NLL | minutes |
|---|---|---|---|
{history}

## Quality (`mace-ros bench prior`, {result['n_targets']} held-out targets)
{table(result)}

best-of-256 p90 error {result['best256_p90_error_m'] * 1000:.2f} mm; single-sample mean error
{result['single_mean_error_m'] * 100:.2f} cm. Machine: {result['machine']}, {result['threads']} threads.
"""
    path = Path(str(checkpoint).removesuffix(".pt") + ".md")
    path.write_text(card)
    return path
