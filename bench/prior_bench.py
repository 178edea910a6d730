"""Quality and speed of an IK prior on held-out targets (position targets, and full-pose ones for a pose prior).

The robot is the one the checkpoint was trained for (`config/<robot>.yaml`). Its tip-error targets
are the Panda's scaled by the arm's reach (the UR5's 0.96 m against the Panda's 0.86 m: 1.12x).

Held-out targets are tip positions (for a pose prior, tip poses) of random self-collision-free
configurations drawn with a seed the training data never used. Orientation errors are scipy's
rotation distance, not the pipeline's log map. A pose prior's best of 256 is the sample nearest in
the pose distance refinement uses (metres + 0.1 m/rad x radians); its two errors are reported.
"""

from __future__ import annotations

import math
import os
import platform
import time
from pathlib import Path

import torch
from scipy.spatial.transform import Rotation

from bench import median_ms, write_report
from mace_ros.paths import DEFAULT_PRIOR, config_path, portable
from mace_ros.prior.checkpoint import load_prior, read_checkpoint
from mace_ros.prior.dataset import generate
from mace_ros.world.collision import CollisionWorld
from mace_ros.ik.refine import RefineOptions
from mace_ros.ik.solver import BatchSolver, SolveRequest
from mace_ros.world.robot import RobotModel, RobotSpec

REFINE_TARGETS = 200  # held-out targets solved one at a time to count refinement iterations
PANDA_REACH = 0.86  # m: the sphere config/panda.yaml bounds its tip by; tip-error targets scale with an arm's reach


def _scaled(r: dict, metres: float) -> float:
    return metres * r.get("reach_scale", 1.0)


TARGETS = {
    "single-sample median tip error": ("<= 4 cm x reach", lambda r: r["single_median_error_m"] <= _scaled(r, 0.04)),
    "best-of-256 median tip error": ("<= 5 mm x reach", lambda r: r["best256_median_error_m"] <= _scaled(r, 0.005)),
    "samples free of self-collision": (">= 97 %", lambda r: r["self_collision_free"] >= 0.97),
    "samples within official limits": ("100 %", lambda r: r["within_limits"] == 1.0),
    "sample 1,024 configurations": ("<= 15 ms", lambda r: r["sample_1024_ms"] <= 15),
    "Adam step on log_prob of 64": ("<= 5 ms", lambda r: r["adam_step_64_ms"] <= 5),
}
POSE_TARGETS = {
    "single-sample median tip error": ("<= 2 cm x reach", lambda r: r["single_median_error_m"] <= _scaled(r, 0.02)),
    "single-sample median orientation error": ("<= 10°", lambda r: r["single_median_rotation_rad"] <= math.radians(10)),
    "best-of-256 median tip error": ("<= 3 mm x reach", lambda r: r["best256_median_error_m"] <= _scaled(r, 0.003)),
    "best-of-256 median orientation error": ("<= 1°", lambda r: r["best256_median_rotation_rad"] <= math.radians(1)),
    **{k: v for k, v in TARGETS.items() if not k.endswith("tip error")},
}
ROTATION_SCALE = RefineOptions().rotation_scale  # m per rad in the pose distance


def _rotation_distance(rotation: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """(N, 3, 3) x (N, 3, 3) → (N,) radians, by scipy (independent of the pipeline's rotation code)."""
    a, b = (Rotation.from_matrix(m.detach().double().numpy()) for m in (rotation, target))
    return torch.from_numpy((a * b.inv()).magnitude()).float()


def robot_config_of(checkpoint: str | os.PathLike) -> str:
    """The shipped robot config of the arm the checkpoint was trained for."""
    return str(config_path(f"{read_checkpoint(checkpoint)['robot']['robot']}.yaml"))


def measure(checkpoint: str | os.PathLike = DEFAULT_PRIOR, n_targets: int = 1000, seed: int = 987_654, threads: int = 2) -> dict:
    torch.set_num_threads(threads)
    robot_config = robot_config_of(checkpoint)
    robot = RobotModel.from_config(robot_config)
    prior = load_prior(checkpoint, robot.spec)
    pose = prior.config.condition == "pose"
    held_out = generate(n_targets, seed=seed, progress=False, robot_config=robot_config)
    positions, rotations = torch.from_numpy(held_out.tip), torch.from_numpy(held_out.rotation)
    targets = prior.condition(positions, rotations)  # the positions themselves for a position prior
    gen = torch.Generator().manual_seed(seed)
    rotation_errors: dict[str, float] = {}
    with torch.no_grad():
        single = prior.sample(targets, 1, generator=gen)[:, 0]
        single_err = (robot.tip_position(single) - positions).norm(dim=1)
        best, best_rot = [], []
        in_limits = []
        for chunk, chunk_rot in zip(targets.split(100), rotations.split(100)):
            q = prior.sample(chunk, 256, generator=gen)
            flat = q.reshape(-1, robot.dof)
            if not pose:
                err = (robot.tip_position(flat).view(len(chunk), 256, 3) - chunk[:, None]).norm(dim=2)
                best.append(err.min(dim=1).values)
            else:
                tip = robot.tip_pose(flat)
                err = (tip[:, :3, 3].view(len(chunk), 256, 3) - chunk[:, None, :3]).norm(dim=2)
                rot = _rotation_distance(tip[:, :3, :3], chunk_rot.repeat_interleave(256, 0)).view(len(chunk), 256)
                pick = (err + ROTATION_SCALE * rot).argmin(dim=1, keepdim=True)
                best.append(err.gather(1, pick)[:, 0])
                best_rot.append(rot.gather(1, pick)[:, 0])
            in_limits.append(robot.within_limits(flat))
        best_err = torch.cat(best)
        within = torch.cat(in_limits).float().mean().item()
        if pose:
            single_rot = _rotation_distance(robot.tip_pose(single)[:, :3, :3], rotations)
            best_rot_err = torch.cat(best_rot)
            rotation_errors = {
                "single_median_rotation_rad": single_rot.median().item(),
                "single_mean_rotation_rad": single_rot.mean().item(),
                "best256_median_rotation_rad": best_rot_err.median().item(),
                "best256_p90_rotation_rad": best_rot_err.quantile(0.9).item(),
            }
        # Where a single sample's error comes from: the held-out configuration's first k joints kept, the rest drawn.
        truth = robot.spec.one_turn(torch.from_numpy(held_out.q))
        from_joint = [(robot.tip_position(prior.complete(truth, k, targets, generator=gen)) - positions).norm(dim=1).median().item()
                      for k in range(robot.dof)]
        # Self-collision on the official meshes, by the exact check (FCL on the triangles, SRDF pairs).
        world = CollisionWorld(robot, padding=0.0)
        checked = prior.sample(targets, 10, generator=gen).reshape(-1, robot.dof)
        self_free = float(world.verify(checked, include_world=False).mean())
        world.close()

    refinement = refinement_steps(prior, robot, positions[:REFINE_TARGETS], rotations[:REFINE_TARGETS] if pose else None)
    timings = {}
    for precision in ("float32", "bfloat16"):
        model = prior.copy().set_precision(precision)
        timings[f"sample_1024_ms_{precision}"] = median_ms(lambda: model.sample(targets[0], 1024), 30)
        tuned = model.train()
        optimizer = torch.optim.Adam(tuned.parameters(), lr=1e-5, fused=True)
        batch = single[:64]

        def adam_step() -> None:
            optimizer.zero_grad(set_to_none=True)
            (-tuned.log_prob(batch, targets[:64]).mean()).backward()
            optimizer.step()

        timings[f"adam_step_64_ms_{precision}"] = median_ms(adam_step, 30)
        with torch.no_grad():
            k = min(200, len(targets))
            q = model.sample(targets[:k], 256, generator=torch.Generator().manual_seed(seed))
            err = (robot.tip_position(q.reshape(-1, robot.dof)).view(k, 256, 3) - positions[:k, None]).norm(dim=2)
            timings[f"best256_median_error_m_{precision}_200"] = err.min(dim=1).values.median().item()
    return {
        "checkpoint": portable(checkpoint),
        "robot": robot.spec.name,
        "reach_scale": robot.spec.reach_radius / PANDA_REACH,
        "condition": prior.config.condition,
        "n_targets": n_targets,
        "single_median_error_m": single_err.median().item(),
        "single_mean_error_m": single_err.mean().item(),
        "best256_median_error_m": best_err.median().item(),
        "best256_p90_error_m": best_err.quantile(0.9).item(),
        "single_median_error_m_drawn_from_joint": from_joint,
        **rotation_errors,
        **refinement,
        "self_collision_free": self_free,
        "within_limits": within,
        **timings,
        "sample_1024_ms": min(timings["sample_1024_ms_float32"], timings["sample_1024_ms_bfloat16"]),
        "adam_step_64_ms": min(timings["adam_step_64_ms_float32"], timings["adam_step_64_ms_bfloat16"]),
        "threads": threads,
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}",
        "training": prior.metadata.get("training", {}).get("data", {}).get("n"),
    }


def refinement_steps(prior, robot: RobotModel, positions: torch.Tensor, rotations: torch.Tensor | None) -> dict:
    """What better starting points save: the node's own solver answers each target alone (free space,
    one answer, no time limit to speak of); how many of its steps (one refinement iteration over the
    request's rows each) come before the first verified answer."""
    world = CollisionWorld(robot, padding=0.0)
    pose = rotations is not None
    solver = BatchSolver(world, prior, generator=torch.Generator().manual_seed(0), pose_prior=prior if pose else None)
    steps, answered = [], 0
    for i, position in enumerate(positions):
        job = solver.admit(SolveRequest(position, time.monotonic() + 30.0, rotation=rotations[i] if pose else None))
        taken = 0
        while job.result is None:
            solver.step()
            taken += 1
        answered += job.result.ok
        if job.result.ok:
            steps.append(taken)
    world.close()
    counted = torch.tensor(steps, dtype=torch.float64) if steps else torch.tensor([math.nan], dtype=torch.float64)
    return {"refine_targets": len(positions), "refine_answered": answered, "refine_steps_median": counted.median().item(),
            "refine_steps_mean": counted.mean().item(), "refine_steps_p90": counted.quantile(0.9).item()}


def table(result: dict) -> str:
    pose = result.get("condition") == "pose"
    values = {
        "single-sample median tip error": f"{result['single_median_error_m'] * 100:.2f} cm",
        "best-of-256 median tip error": f"{result['best256_median_error_m'] * 1000:.2f} mm",
        **({
            "single-sample median orientation error": f"{math.degrees(result['single_median_rotation_rad']):.2f}°",
            "best-of-256 median orientation error": f"{math.degrees(result['best256_median_rotation_rad']):.2f}°",
        } if pose else {}),
        "samples free of self-collision": f"{result['self_collision_free'] * 100:.1f} %",
        "samples within official limits": f"{result['within_limits'] * 100:.1f} %",
        "sample 1,024 configurations": f"{result['sample_1024_ms_float32']:.1f} ms fp32 / {result['sample_1024_ms_bfloat16']:.1f} ms bf16",
        "Adam step on log_prob of 64": f"{result['adam_step_64_ms_float32']:.1f} ms fp32 / {result['adam_step_64_ms_bfloat16']:.1f} ms bf16",
    }
    lines = ["| metric | measured | target | met |", "|---|---|---|---|"]
    for name, (goal, check) in (POSE_TARGETS if pose else TARGETS).items():
        lines.append(f"| {name} | {values[name]} | {goal} | {'yes' if check(result) else 'NO'} |")
    return "\n".join(lines)


def run(checkpoint: str | os.PathLike = DEFAULT_PRIOR, report_dir: str | os.PathLike = "bench/reports", n_targets: int = 1000) -> dict:
    result = measure(checkpoint, n_targets)
    text = table(result)
    print(text)
    pose = result["condition"] == "pose"
    name = ("pose_prior" if pose else "prior") if result["robot"] == "panda" else f"{result['robot']}_{'pose_prior' if pose else 'prior'}"
    write_report(
        report_dir, name, result,
        f"# {'Pose prior' if pose else 'Prior'} benchmark\n\n`mace-ros bench prior --prior {portable(checkpoint)}` on {result['machine']}, "
        f"{result['threads']} threads, {n_targets} held-out {'poses' if pose else 'targets'} of the {result['robot']} "
        f"(tip-error targets x {result['reach_scale']:.2f}, its reach over the Panda's).\n\n{text}\n\n{_spread(result)} Quality rows use float32; "
        f"with bfloat16 hidden layers the best-of-256 median error on the first 200 targets is "
        f"{result['best256_median_error_m_bfloat16_200'] * 1000:.2f} mm (float32: {result['best256_median_error_m_float32_200'] * 1000:.2f} mm). "
        f"'met' uses the faster precision.\n"
    )
    return result


def _spread(result: dict) -> str:
    """The p90 and mean figures beside the table's medians."""
    text = (f"best-of-256 p90 tip error {result['best256_p90_error_m'] * 1000:.2f} mm; single-sample mean tip error "
            f"{result['single_mean_error_m'] * 100:.2f} cm.")
    if "single_median_error_m_drawn_from_joint" in result:
        profile = ", ".join(f"{e * 100:.2f}" for e in result["single_median_error_m_drawn_from_joint"])
        text += (f" Single-sample median tip error (cm) with the held-out configuration's first k joints kept and the rest drawn, "
                 f"k = 0..{len(result['single_median_error_m_drawn_from_joint']) - 1}: {profile} (a joint whose conditional the "
                 f"net gets wrong shows as a step).")
    if "refine_steps_median" in result:
        text += (f" Refinement (the node's solver, one answer per target in free space, {result['refine_targets']} targets, "
                 f"{result['refine_answered']} answered): a first verified answer after a median of "
                 f"{result['refine_steps_median']:.0f} solver steps (mean {result['refine_steps_mean']:.1f}, p90 "
                 f"{result['refine_steps_p90']:.0f}), a step being one refinement iteration of the request's rows.")
    if result.get("condition") == "pose":
        text += (f" Orientation: best-of-256 p90 {math.degrees(result['best256_p90_rotation_rad']):.2f}°, single-sample mean "
                 f"{math.degrees(result['single_mean_rotation_rad']):.2f}°.")
    return text


def folded(training: dict) -> str:
    """The card's note on joints trained within one turn (a multi-turn joint's limits hold each pose more than once)."""
    joints = training.get("folded_to_one_turn")
    if not joints:
        return ""
    return (f"\n- joints whose limits span a full turn or more ({', '.join(joints)}) are folded into the turn about"
            "\n  their limits' middle before training: the same poses, one mode each instead of two or three.")


def lineage(training: dict) -> str:
    """The card's note on the checkpoint a fine-tuning run started from."""
    source = training.get("init_from")
    if not source:
        return ""
    return (f"\n- fine-tuned: started from `{source['checkpoint']}` ({source['epochs_done']} epochs on {source['data_n']:,}"
            f" configurations, best val NLL {source['best_val_nll']:.4f}), under a fresh schedule.")


def write_model_card(checkpoint: str | os.PathLike, result: dict, command: str) -> Path:
    """`<checkpoint>.md`: how the prior was made and what `mace-ros bench prior` measured on it."""
    payload = load_prior(checkpoint).metadata
    training, data = payload["training"], payload["training"]["data"]
    config = training["config"]
    history = "\n".join(
        f"| {h['epoch']} | {h['train_nll']:.4f} | {h['val_nll']:.4f} | {h['seconds'] / 60:.1f} |" for h in training["history"]
    )
    pose = result["condition"] == "pose"
    fed = ("the target pose of `{tip}` (in `{base}`: position and the 6-D rotation representation, the first two "
           "columns of the rotation matrix)" if pose else "the target position of `{tip}` (in\n`{base}`)").format(
        tip=payload["robot"]["tip_link"], base=payload["robot"]["base_link"])
    robot = RobotSpec.from_yaml(robot_config_of(checkpoint))
    architecture = payload["architecture"]
    frames = (", and the same target in joint *i*'s own frame (placed by joints 1..i-1: the forward kinematics a plain net "
              "must learn)" if architecture.get("frame_features") else "")
    card = f"""# {robot.name} IK {'pose ' if pose else ''}prior — model card

The autoregressive IK prior of MACE (Krupnik et al., CoRL 2023, appendix B): joint *i* of the {robot.name}
from a {architecture['components']}-component 1-D Gaussian mixture, truncated to the official limits, whose parameters come from
a {architecture['layers']} x {architecture['hidden']} LeakyReLU net fed {fed} and joints 1..i-1{frames}. {sum(v.numel() for v in load_prior(checkpoint).parameters()):,} parameters.

## How it was made
```bash
mace-ros gen-data --n {data['n']} --seed {data['seed']} --workers {data['workers']} --robot-config {config['robot_config']} --out {config['data']}
{command}
```
- data: {data['n']:,} uniform random configurations within the official limits, free of self-collision
  in PyBullet on the description of the day (`{data['urdf']}`, {len(data['self_collision_pairs'])} checked pairs, joints
  off the chain at {data['fixed_joints'] or 'none'}); generated in {data['seconds']:.0f} s
  on {data['workers']} workers; {training['n_train']:,} train / {training['n_val']:,} validation.{folded(training)}
- training: Adam, lr {config['lr']} with warm-up and cosine decay over {config['epochs']} epochs, batch
  {config['batch_size']}, seed {config['seed']}, {training['epochs_done']} epochs done in
  {training['seconds'] / 60:.1f} min wall time on {config['threads'] or 'all'} CPU thread(s){' (stopped at the --max-minutes limit)' if training['stopped_early'] else ''}.{lineage(training)}

| epoch | train NLL | val NLL | minutes |
|---|---|---|---|
{history}

## Quality (`mace-ros bench prior --prior {portable(checkpoint)}`, {result['n_targets']} held-out targets)
{table(result)}

{_spread(result)} Machine: {result['machine']}, {result['threads']} threads.
The self-collision share above is measured on the robot description in use now (`{portable(robot_config_of(checkpoint))}`:
the official meshes and SRDF pairs, {len(robot.self_collision_pairs)} checked) by the exact check, FCL on the triangles.
"""
    path = Path(str(checkpoint).removesuffix(".pt") + ".md")
    path.write_text(card)
    return path
