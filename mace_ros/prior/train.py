"""Maximum-likelihood training of a prior (position- or pose-conditioned), with validation NLL,
checkpoints and resume."""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from mace_ros.errors import InvalidInputError
from mace_ros.prior.checkpoint import check_robot, load_prior, read_checkpoint, save_prior
from mace_ros.paths import portable
from mace_ros.prior.dataset import Dataset
from mace_ros.prior.model import AutoregressiveGMM, PriorConfig
from mace_ros.world.robot import DEFAULT_ROBOT_CONFIG, RobotModel, RobotSpec


@dataclass
class TrainConfig:
    data: str
    out: str
    epochs: int = 10
    batch_size: int = 2048
    lr: float = 1e-3
    val_fraction: float = 0.01
    seed: int = 0
    threads: int | None = None
    max_minutes: float | None = None
    device: str = "cpu"
    robot_config: str = str(DEFAULT_ROBOT_CONFIG)
    condition: str = "position"  # "position" (the paper's prior) or "pose" (position + 6-D rotation)
    init_from: str | None = None  # a checkpoint whose weights start this run, under a fresh schedule
    components: int = PriorConfig.components  # mixture components per joint: more where a joint's solutions are several points
    frame_features: bool = False  # each joint's net also sees the target in its frame (`PriorConfig.frame_features`)


@torch.no_grad()
def validation_nll(model: AutoregressiveGMM, q: torch.Tensor, condition: torch.Tensor, batch: int = 8192) -> float:
    total = 0.0
    for start in range(0, len(q), batch):
        total += -model.log_prob(q[start : start + batch], condition[start : start + batch]).sum().item()
    return total / len(q)


def _initial_weights(config: TrainConfig, spec: RobotSpec, wanted: PriorConfig) -> AutoregressiveGMM | None:
    """The checkpoint a fine-tuning run starts from: same robot, condition and architecture, or refused."""
    if not config.init_from:
        return None
    source = load_prior(config.init_from, spec)
    if source.config != wanted:
        raise InvalidInputError(f"--init-from {config.init_from}: its architecture {source.config.to_dict()} is not this run's {wanted.to_dict()}")
    return source


def _lineage(model: AutoregressiveGMM) -> dict:
    """What a fine-tuned checkpoint records of the one it started from."""
    training = model.metadata.get("training", {})
    return {"epochs_done": training.get("epochs_done"), "best_val_nll": training.get("best_val_nll"), "data_n": training.get("data", {}).get("n")}


def train(config: TrainConfig, resume: bool = False) -> AutoregressiveGMM:
    if config.components < 1:
        raise InvalidInputError(f"--components must be at least 1, got {config.components}")
    if config.threads:
        torch.set_num_threads(config.threads)
    device = torch.device(config.device)
    data = Dataset.load(config.data)
    spec = RobotSpec.from_yaml(config.robot_config)
    check_robot(data.meta, spec, config.data)
    if config.condition == "pose" and data.rotation is None:
        raise InvalidInputError(f"{config.data} has no tip rotations (made before poses): regenerate it with gen-data")
    gen = torch.Generator().manual_seed(config.seed)
    order = torch.randperm(len(data.q), generator=gen)
    n_val = max(1, int(len(order) * config.val_fraction))
    q_all, tip_all = spec.one_turn(torch.from_numpy(data.q)), torch.from_numpy(data.tip)
    tip_train = tip_all[order[n_val:]]
    torch.manual_seed(config.seed)  # the initial weights too: a run is the same whatever ran before it
    architecture = PriorConfig(dof=spec.dof, condition=config.condition, components=config.components,
                               frame_features=config.frame_features)
    model = AutoregressiveGMM(
        torch.tensor(spec.lower), torch.tensor(spec.upper), tip_train.mean(0), tip_train.std(0), architecture,
        chain=RobotModel(spec).joint_offsets() if config.frame_features else None,
    ).to(device)
    initial = _initial_weights(config, spec, model.config)
    if initial is not None:
        model.load_state_dict(initial.state_dict())  # its input normalisation too: the net was trained on that scale
    rotation = torch.from_numpy(data.rotation) if config.condition == "pose" else None
    cond_all = model.condition(tip_all, rotation).cpu()
    q_val, cond_val = q_all[order[:n_val]].to(device), cond_all[order[:n_val]].to(device)
    q_train, cond_train = q_all[order[n_val:]].to(device), cond_all[order[n_val:]].to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr, fused=True)
    steps_per_epoch = math.ceil(len(q_train) / config.batch_size)
    total_steps = steps_per_epoch * config.epochs
    warmup = max(1, min(500, total_steps // 10))
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: min(1.0, (s + 1) / warmup) * 0.5 * (1 + math.cos(math.pi * min(s, total_steps) / total_steps))
    )
    last_path = Path(str(config.out).removesuffix(".pt") + ".last.pt")
    history: list[dict] = []
    start_epoch, elapsed_before, best = 0, 0.0, math.inf
    if resume and last_path.exists():
        state = read_checkpoint(last_path)
        model.load_state_dict(state["state_dict"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        gen.set_state(state["generator"])
        start_epoch, history = state["training"]["epochs_done"], state["training"]["history"]
        elapsed_before, best = state["training"]["seconds"], state["training"]["best_val_nll"]
        print(f"resuming after epoch {start_epoch} ({elapsed_before:.0f} s so far, best val NLL {best:.4f})")

    started = time.perf_counter()
    deadline = started + config.max_minutes * 60 if config.max_minutes else math.inf
    stopped_early = False
    for epoch in range(start_epoch, config.epochs):
        model.train()
        perm = torch.randperm(len(q_train), generator=gen).to(device)
        bar = tqdm(range(steps_per_epoch), desc=f"epoch {epoch + 1}/{config.epochs}", unit="step")
        running = 0.0
        for step in bar:
            idx = perm[step * config.batch_size : (step + 1) * config.batch_size]
            loss = -model.log_prob(q_train[idx], cond_train[idx]).mean()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            scheduler.step()
            running = 0.98 * running + 0.02 * loss.item() if step else loss.item()
            if step % 50 == 0:
                bar.set_postfix(nll=f"{running:.3f}", lr=f"{scheduler.get_last_lr()[0]:.1e}")
            if time.perf_counter() > deadline:
                stopped_early = True
                break
        model.eval()
        val = validation_nll(model, q_val, cond_val)
        seconds = elapsed_before + time.perf_counter() - started
        history.append({"epoch": epoch + 1, "train_nll": round(running, 4), "val_nll": round(val, 4), "seconds": round(seconds, 1)})
        print(f"epoch {epoch + 1}: train NLL {running:.4f}  val NLL {val:.4f}  ({seconds:.0f} s)")
        training = {
            "config": {**asdict(config), "robot_config": portable(config.robot_config)},
            "data": data.meta,
            "init_from": None if initial is None else {"checkpoint": portable(config.init_from), **_lineage(initial)},
            "folded_to_one_turn": [spec.joint_names[i] for i in spec.multi_turn_joints()],
            "n_train": len(q_train),
            "n_val": n_val,
            "epochs_done": epoch + 1,
            "history": history,
            "seconds": round(seconds, 1),
            "best_val_nll": min(best, val),
            "stopped_early": stopped_early,
        }
        if val < best:
            best = val
            save_prior(config.out, model, spec, training, {"val_nll": round(val, 4)})
        save_prior(
            last_path, model, spec, training, {"val_nll": round(val, 4)},
            extra={"optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(), "generator": gen.get_state()},
        )
        if stopped_early:
            print(f"stopped at the {config.max_minutes} min wall-time limit")
            break
    return load_prior(config.out, device=device)
