"""`mace-ros`: the project's command line (data generation, prior training, benchmarks, a client)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _robot_config(args: argparse.Namespace) -> str:
    """The robot config to train for: `--robot-config`, or one written for `--urdf` (+ `--srdf`, chain)."""
    if not args.urdf:
        return args.robot_config
    from mace_ros.world.description import robot_config_from_description

    urdf = Path(args.urdf).resolve()
    return str(robot_config_from_description(urdf.read_text(), Path(args.srdf).read_text() if args.srdf else "",
                                             args.base_link, args.tip_link, args.group, base_dir=urdf.parent))


def _gen_data(args: argparse.Namespace) -> int:
    from mace_ros.prior.dataset import generate

    data = generate(args.n, seed=args.seed, workers=args.workers, robot_config=_robot_config(args))
    data.save(args.out)
    print(f"wrote {len(data.q)} configurations to {args.out} in {data.meta['seconds']} s")
    return 0


def _train_prior(args: argparse.Namespace) -> int:
    from mace_ros.prior.train import TrainConfig, train

    config = TrainConfig(
        data=args.data,
        out=args.out,
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        val_fraction=args.val_fraction,
        seed=args.seed,
        threads=args.threads,
        max_minutes=args.max_minutes,
        device=args.device,
        robot_config=_robot_config(args),
        condition=args.condition,
        init_from=args.init_from,
        components=args.components,
        frame_features=args.frame_features,
    )
    train(config, resume=args.resume)
    return 0


def _checkout_benchmarks() -> None:
    """The benchmarks live in the repository's `bench/`, outside the installed package: from the
    repository's root, make them importable."""
    root = Path.cwd()
    if not (root / "bench" / "__init__.py").is_file():
        raise SystemExit("`mace-ros bench` and `mace-ros scene-targets` run from the repository's root: "
                         "the benchmarks (bench/) are not installed with the package")
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))


def _scene_targets(args: argparse.Namespace) -> int:
    _checkout_benchmarks()
    from bench.certify import CertifyConfig, WalkConfig
    from bench.scenes import SCENE_NAMES, certify_goals, load_scene, restart_record, walk_goals, walk_record, write_targets

    if args.pose:
        return _pose_targets(args)
    config = CertifyConfig(max_restarts=args.restarts, budget_s=args.budget)
    for name in args.scenes or SCENE_NAMES:
        scene = load_scene(name)
        if args.walk or scene.certified_by == "walk":
            try:
                goals, witnesses = walk_goals(scene, args.n, seed=args.seed, walks=args.walks)
            except RuntimeError as stalled:
                raise SystemExit(f"{name}: {stalled}; nothing written") from None
            write_targets(scene.path, goals, witnesses, walk_record(len(goals), args.seed, args.walks, WalkConfig()))
            print(f"{name}: {len(goals)} goals from {args.walks} walks into its regions, written to {scene.path}")
            continue
        goals, witnesses, drawn = certify_goals(scene, args.n, seed=args.seed, max_draws=args.max_draws, config=config)
        write_targets(scene.path, goals, witnesses, restart_record(drawn, len(goals), args.seed, config))
        print(f"{name}: {len(goals)} of {drawn} drawn goals certified, written to {scene.path}")
    return 0


def _pose_targets(args: argparse.Namespace) -> int:
    from bench.pose_bench import POSE_SCENES, certify_pose_goals, save_goals
    from bench.scenes import load_scene

    for name in args.scenes or POSE_SCENES:
        goals = certify_pose_goals(load_scene(name), args.n, seed=args.seed)
        path = save_goals(goals)
        print(f"{name}: {len(goals)} full-pose goals from {goals.drawn} drawn configurations "
              f"({goals.in_region} in a region checked), written to {path}")
    return 0


def _bench(args: argparse.Namespace) -> int:
    _checkout_benchmarks()
    suites = args.suite or ["prior", "ik"]
    if "prior" in suites:
        from bench import prior_bench

        result = prior_bench.run(args.prior, args.report_dir, n_targets=args.targets)
        if args.model_card:
            print(f"model card: {prior_bench.write_model_card(args.prior, result, args.model_card)}")
    if "ik" in suites:
        from bench import ik_bench

        ik_bench.run(args.prior, args.report_dir)
    if "node" in suites:
        from bench import node_bench

        node_bench.run(args.report_dir)
    if "scenes" in suites:
        from bench import scenes_bench

        scenes_bench.run(args.report_dir, scenes_bench.ScenesBenchSettings(goals=args.goals), scenes=tuple(args.scenes) or scenes_bench.SCENE_NAMES)
    if "pose" in suites:
        from bench import pose_bench

        pose_bench.run(args.report_dir, pose_bench.PoseBenchSettings(goals=args.goals, node=not args.no_node),
                       scenes=tuple(args.scenes) or pose_bench.POSE_SCENES)
    if "load" in suites:
        from bench import load_bench

        duration = {} if args.duration is None else {"duration_s": args.duration}
        load_bench.run(args.report_dir, load_bench.LoadSettings(**duration, clients=args.clients,
                                                                node_args=tuple(a for p in args.node_param for a in ("-p", p))))
    if "soak" in suites:
        from bench import load_bench

        load_bench.soak(args.report_dir, args.minutes)
    if "contention" in suites:
        from bench import contention_bench

        given = {"goals": args.goals, "duration_s": args.duration, "scenes": tuple(args.scenes) or None}
        contention_bench.run(args.report_dir, contention_bench.ContentionSettings(**{k: v for k, v in given.items() if v is not None}))
    if "batch" in suites:
        from bench import batch_bench

        batch_bench.run(args.report_dir)
    if "scene-tune" in suites:
        from bench import scene_tune_bench

        scene_tune_bench.run(args.report_dir, tuple(args.scenes) or scene_tune_bench.SCENES)
    if "scene-background" in suites:
        from bench import scene_background_bench

        scene_background_bench.run(args.report_dir, tuple(args.scenes) or scene_background_bench.SCENES)
    if "speed" in suites:
        from bench import speed_bench

        speed_bench.run(args.report_dir, scenes=tuple(args.scenes) or speed_bench.SCENE_NAMES, goals=args.goals or speed_bench.GOALS)
    return 0


def _call(args: argparse.Namespace) -> int:
    """A bare-machine stand-in for `ros2 service call` / `ros2 action send_goal` against ik_server."""
    from mace_ros.ros.client import IKClient, box_object

    client = IKClient(server=args.server, timeout=args.wait)
    try:
        if args.what == "compute_ik":
            r = client.compute_ik(args.values[:3], timeout=args.timeout, orientation=args.orientation or (0.0, 0.0, 0.0, 1.0))
            print(r.error_code.val, r.error_code.message)
            print(dict(zip(r.solution.joint_state.name, r.solution.joint_state.position)))
            ok = r.error_code.val == 1
        elif args.what == "compute_ik_batch":
            if not args.values or len(args.values) % 3:
                print("compute_ik_batch takes X Y Z for each goal", file=sys.stderr)
                return 2
            goals = [args.values[k:k + 3] for k in range(0, len(args.values), 3)]
            orientations = [args.orientation] * len(goals) if args.orientation else None
            r = client.compute_ik_batch(goals, timeout=args.timeout, orientations=orientations)
            for goal, code, state in zip(goals, r.error_codes, r.solutions):
                print(goal, code.val, code.message)
                if code.val == 1:
                    print("  ", [round(v, 4) for v in state.joint_state.position])
            ok = all(code.val == 1 for code in r.error_codes)
        elif args.what == "sample_ik":
            r = client.sample_ik(args.values[:3], num_solutions=args.n, timeout=args.timeout, use_tuned=True, orientation=args.orientation)
            print(r.error_code.val, r.error_code.message)
            angles = list(r.orientation_errors) or [None] * len(r.solutions)
            for js, e, a in zip(r.solutions, r.position_errors, angles):
                turn = f", {a:.4f} rad" if a is not None else ""
                print(f"  error {e * 1000:.3f} mm{turn}: {[round(v, 4) for v in js.position]}")
            ok = r.error_code.val == 1
        elif args.what == "tune":
            feedback: list = []
            accepted, status, result = client.tune(args.values[:3], time_budget=args.timeout, feedback=feedback, orientation=args.orientation)
            print("accepted" if accepted else "rejected", status, result.error_code.message if result else "")
            if result:
                print(f"  success rate {result.success_rate:.3f}, mean score {result.mean_score:.3f}, {result.iterations} iterations")
            ok = accepted
        elif args.what == "add_box":
            size, position = args.values[:3], args.values[3:6]
            r = client.apply([box_object(args.id, size, position)])
            print(r.success, r.message, "scene version", r.scene_version)
            ok = r.success
        else:
            r = client.clear()
            print(r.message)
            ok = r.success
    finally:
        client.close()
    return 0 if ok else 1


def _description_arguments(parser: argparse.ArgumentParser) -> None:
    from mace_ros.world.robot import DEFAULT_ROBOT_CONFIG

    parser.add_argument("--robot-config", default=str(DEFAULT_ROBOT_CONFIG))
    parser.add_argument("--urdf", default="", help="the robot's URDF instead of --robot-config (meshes by package:// or file://)")
    parser.add_argument("--srdf", default="", help="its SRDF: the group's chain, disabled collision pairs, named poses")
    parser.add_argument("--base-link", default="", help="the chain's base (default: the SRDF group's)")
    parser.add_argument("--tip-link", default="", help="the chain's tip (default: the SRDF group's)")
    parser.add_argument("--group", default="", help="the SRDF group (default: its first chain)")


def build_parser() -> argparse.ArgumentParser:
    from mace_ros.paths import DEFAULT_PRIOR

    parser = argparse.ArgumentParser(prog="mace-ros", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    gen = sub.add_parser("gen-data", help="sample self-collision-free configurations and their tip poses")
    gen.add_argument("--n", type=int, default=5_000_000)
    gen.add_argument("--seed", type=int, default=0)
    gen.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    _description_arguments(gen)
    gen.add_argument("--out", required=True, help="output .npz")
    gen.set_defaults(func=_gen_data)

    tr = sub.add_parser("train-prior", help="train the autoregressive GMM prior (position or pose) on a gen-data file")
    tr.add_argument("--data", required=True)
    tr.add_argument("--out", required=True, help="checkpoint path (.pt); a '.last.pt' beside it allows --resume")
    tr.add_argument("--epochs", type=int, default=10)
    tr.add_argument("--batch-size", type=int, default=2048)
    tr.add_argument("--lr", type=float, default=1e-3)
    tr.add_argument("--val-fraction", type=float, default=0.01)
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--threads", type=int, default=None)
    tr.add_argument("--max-minutes", type=float, default=None, help="stop (and save) after this wall time")
    tr.add_argument("--device", default="cpu")
    _description_arguments(tr)
    tr.add_argument("--resume", action="store_true")
    tr.add_argument("--init-from", default=None, metavar="CHECKPOINT",
                    help="start from this checkpoint's weights (same robot, condition and architecture) under a fresh "
                         "schedule: fine-tuning a shipped prior with a low --lr on more data")
    tr.add_argument("--components", type=int, default=2,
                    help="Gaussian mixture components per joint (more where a joint's solutions given the ones before it are several)")
    tr.add_argument("--frame-features", action="store_true",
                    help="each joint's net also sees the target in that joint's frame, placed by the joints before it "
                         "(the forward kinematics a plain net must learn; a UR5's priors need it)")
    tr.add_argument("--condition", choices=["position", "pose"], default="position",
                    help="condition on the tip position (the paper's prior) or the full pose")
    tr.set_defaults(func=_train_prior)

    sc = sub.add_parser("scene-targets", help="draw goals in the benchmark scenes' regions, certify them independently "
                                              "(Pinocchio + Coal) and write the certified ones into bench/scenes/*.yaml")
    sc.add_argument("scenes", nargs="*", help="scene names (default: all)")
    sc.add_argument("--n", type=int, default=30, help="certified goals wanted per scene")
    sc.add_argument("--seed", type=int, default=0)
    sc.add_argument("--max-draws", type=int, default=200, help="stop drawing goals after this many")
    sc.add_argument("--restarts", type=int, default=3000, help="certifier restarts per goal at most")
    sc.add_argument("--budget", type=float, default=4.0, help="certifier seconds per goal at most")
    sc.add_argument("--walk", action="store_true",
                    help="witnesses first: goals are the tips of collision-free configurations random walks led into "
                         "the regions (for scenes too tight for random restarts; a scene certified so keeps the method)")
    sc.add_argument("--walks", type=int, default=6, help="with --walk: independent walks to spread the goals over")
    sc.add_argument("--pose", action="store_true",
                    help="full-pose goals instead (default scenes: free table shelf shelf3 side_box): uniform random "
                         "configurations the oracle finds collision-free with the tip in the scene's region; writes "
                         "bench/data/pose_<scene>.npz (--max-draws, --restarts, --budget do not apply)")
    sc.set_defaults(func=_scene_targets)

    be = sub.add_parser("bench", help="run benchmarks, print tables and write reports (default suites: prior, ik)")
    be.add_argument("suite", nargs="*", choices=["prior", "ik", "node", "scenes", "pose", "load", "soak", "contention", "speed", "batch",
                                                    "scene-tune", "scene-background"])
    be.add_argument("--duration", type=float, default=None,
                    help="seconds of load: the load suite's (default 60); contention: per closed-loop client count (default 15)")
    be.add_argument("--clients", type=int, default=8, help="client threads for the load suite")
    be.add_argument("--minutes", type=float, default=10.0, help="length of the soak suite")
    be.add_argument("--node-param", nargs="*", default=[], metavar="NAME:=VALUE",
                    help="node parameters for the load suite, e.g. --node-param max_batch:=4")
    be.add_argument("--prior", default=str(DEFAULT_PRIOR))
    be.add_argument("--report-dir", default="bench/reports")
    be.add_argument("--targets", type=int, default=1000, help="held-out targets for the prior suite")
    be.add_argument("--goals", type=int, default=None,
                    help="certified goals per scene for the scenes and pose suites (default: all) and, per condition, contention (default: 30)")
    be.add_argument("--scenes", nargs="+", default=[], metavar="SCENE",
                    help="scenes for the scenes, contention and speed suites (default: all), the pose suite (default: free table shelf shelf3 side_box) "
                         "and the scene-tune and scene-background suites (default: their own)")
    be.add_argument("--no-node", action="store_true", help="pose suite: the peers only, no ik_server")
    be.add_argument("--model-card", metavar="TRAIN_COMMAND", default="",
                    help="also write <prior>.md from the checkpoint's metadata, this run and the training command given")
    be.set_defaults(func=_bench)

    ca = sub.add_parser("call", help="call a running ik_server (compute_ik/sample_ik/tune X Y Z [--orientation QX QY QZ QW], "
                                     "add_box SX SY SZ X Y Z, clear)")
    ca.add_argument("what", choices=["compute_ik", "compute_ik_batch", "sample_ik", "tune", "add_box", "clear"])
    ca.add_argument("values", nargs="*", type=float)
    ca.add_argument("--n", type=int, default=8, help="solutions for sample_ik")
    ca.add_argument("--orientation", nargs=4, type=float, metavar=("QX", "QY", "QZ", "QW"), default=None,
                    help="target orientation: the full pose (compute_ik without it sends the message's default, identity)")
    ca.add_argument("--timeout", type=float, default=0.0, help="request timeout / tuning budget, s (0: the node's default)")
    ca.add_argument("--id", default="box", help="object id for add_box")
    ca.add_argument("--server", default="mace_ik_server")
    ca.add_argument("--wait", type=float, default=30.0, help="seconds to wait for the server")
    ca.set_defaults(func=_call)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
