"""The `swarmnav` command: one subcommand per job, each a thin layer over a library function.

Imports are lazy so that `swarmnav fly` on a vehicle needs only the runtime's dependencies.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from swarmnav import args as typed
from swarmnav.runtime.errors import SwarmnavError
from swarmnav.runtime.reports import write_report_json as _write_json

SCENARIOS = ("easy", "medium", "hard")
PLACEMENTS = ("box", "separated", "uniform")  # sim_hil.scenario.OBSTACLE_PLACEMENTS, kept here so --help imports no numpy
COLLISION_MODELS = ("crash", "fly-on")  # sim_hil.scenario.COLLISION_MODELS
BOUNDARIES = ("collision", "stop")  # sim_hil.scenario.BOUNDARIES
DEFAULT_PLACEMENT = "box"  # sim_hil.scenario.DEFAULT_PLACEMENT
MAX_OBSTACLES = 1000  # runtime.mission.MAX_OBSTACLES: what a mission may hold
SHIELD_MODES = ("off", "cbf")  # runtime.shield.SHIELD_MODES
ACTION_MODES = ("mean", "sample")  # train.policy.ACTION_MODES (named here: the parser imports no torch)


def _add_world_args(p: argparse.ArgumentParser, default_scenario: str = "hard") -> None:
    p.add_argument("--scenario", choices=SCENARIOS, default=default_scenario)
    p.add_argument("--uavs", type=typed.uav_count, default=None, help="override the preset's number of UAVs (5)")
    p.add_argument("--obstacles", type=typed.int_in(0, MAX_OBSTACLES), default=None,
                   help=f"override the preset's number of obstacles (at most {MAX_OBSTACLES})")  # fmt: skip
    p.add_argument("--placement", choices=PLACEMENTS, default=None,
                   help="obstacle placement: centres anywhere in the box (default), fully inside and never "
                        "overlapping, or fully inside and independent (docs/WORLD.md)")  # fmt: skip


# -- world ---------------------------------------------------------------------------------------
def cmd_world(args: argparse.Namespace) -> int:
    from swarmnav.sim_hil.scenario import generate_scenario, scenario_config

    config = scenario_config(args.scenario, args.uavs, args.obstacles, args.placement)
    scenario = generate_scenario(config, args.seed)
    print(f"scenario {config.scenario} seed {args.seed}: {config.n_uavs} UAVs, {config.n_obstacles} obstacles")
    for i, (s, t) in enumerate(zip(scenario.starts, scenario.targets)):
        dist = float(((t - s) ** 2).sum() ** 0.5)
        print(f"  uav {i}: start ({s[0]:.2f}, {s[1]:.2f}, {s[2]:.2f}) -> target ({t[0]:.2f}, {t[1]:.2f}, {t[2]:.2f})"
              f"  {dist:.2f} m")  # fmt: skip
    if args.stats:
        from swarmnav.sim_hil.stats import neighbourhood_counts

        counts = neighbourhood_counts(config, args.stats)
        print(f"entities within {config.sensor_range_m:g} m per agent over {args.stats} scenarios "
              "(UAVs on their start-target lines):")  # fmt: skip
        print("  " + "  ".join(f"{k} {v:.1f}" for k, v in counts.items()))
    if args.reachability:
        from swarmnav.sim_hil.stats import reachability

        r = reachability(config, args.reachability, seed=args.seed, margin_m=args.margin)
        print(f"targets reachable around the obstacles (UAV sphere, {args.margin:g} m margin, 5 cm voxels), "
              f"{args.reachability} scenarios from seed {args.seed}: {r['reachable_pct']:.1f} % of {r['uavs']} UAVs")  # fmt: skip
    if args.plot:
        from swarmnav.sim_hil.plot import plot_scenario

        print(f"wrote {plot_scenario(scenario, config, args.plot)}")
    if args.mission_out:
        from swarmnav.runtime.mission import make_mission, write_mission

        mission = make_mission(
            scenario.starts, scenario.targets, scenario.obstacles, swarm=args.swarm,
            arena_size_m=config.arena_size_m, uav_radius_m=config.uav_radius_m,
            obstacle_radius_m=config.obstacle_radius_m, sensor_range_m=config.sensor_range_m,
            scenario={"name": config.scenario, "seed": args.seed},
        )  # fmt: skip
        write_mission(mission, args.mission_out)
        print(f"wrote {args.mission_out}")
    return 0


# -- eval ----------------------------------------------------------------------------------------
def load_policy(spec: str, config, actions: str = "mean", seed: int = 0):
    """`scripted:goto`, `scripted:apf`, a checkpoint (.pt) or an exported actor (.onnx); actions "sample" (a graph
    actor's checkpoint only): the training's Gaussian draws instead of the mean."""
    if actions != "mean" and (spec.startswith("scripted:") or Path(spec).suffix == ".onnx"):
        raise SwarmnavError(f"--actions {actions}: only a trained graph actor's checkpoint (.pt) samples; {spec} "
                            f"has one action per observation (its mean)")  # fmt: skip
    if spec.startswith("scripted:"):
        from swarmnav.sim_hil.scripted import scripted_controller

        return scripted_controller(spec.split(":", 1)[1], config)
    path = Path(spec)
    if not path.exists():
        raise SwarmnavError(f"{spec}: no such policy file (or use scripted:goto / scripted:apf)")
    if path.suffix == ".onnx":
        from swarmnav.runtime.actor import OnnxPolicy

        return OnnxPolicy(path)
    from swarmnav.train.recurrent_policy import RecurrentPolicy, is_recurrent_checkpoint

    if is_recurrent_checkpoint(path):  # RMAPPO, RMADDPG, RMATD3: a GRU actor with a memory per world
        if actions != "mean":
            raise SwarmnavError(f"--actions {actions}: {spec} is a baseline's recurrent actor, evaluated by its mean "
                                f"(or, for RMADDPG/RMATD3, its deterministic action) only")  # fmt: skip
        return RecurrentPolicy(path)
    from swarmnav.train.policy import TorchPolicy

    return TorchPolicy(path, actions=actions, seed=seed)


def cmd_eval(args: argparse.Namespace) -> int:
    from swarmnav.sim_hil.evaluate import evaluate
    from swarmnav.sim_hil.metrics import summary_lines
    from swarmnav.sim_hil.scenario import scenario_config

    config = scenario_config(args.scenario, args.uavs, args.obstacles, args.placement)
    config = dataclasses.replace(config, collision_model=args.collision_model, boundary=args.boundary)
    if args.max_steps is not None:
        config = dataclasses.replace(config, max_steps=args.max_steps)
    policy = load_policy(args.policy, config, args.actions, args.seed)
    k = getattr(policy, "k", 24)
    shield = None
    if args.shield == "cbf":
        from swarmnav.sim_hil.evaluate import world_shield

        shield = world_shield(config)
    report = evaluate(policy, config, args.episodes, args.seed, n_worlds=args.worlds, k=k, progress=not args.quiet,
                      shield=shield)  # fmt: skip
    s = report.summary
    print(f"{args.policy} on {config.scenario} ({config.n_uavs} UAVs, "
          f"{config.n_obstacles} {config.obstacle_placement} obstacles), "
          f"{s['episodes']} episodes from seed {args.seed}, shield {args.shield}, {args.actions} actions:")  # fmt: skip
    print("\n".join(summary_lines(s)))
    if shield is not None:
        sh = s["shield"]
        print(f"  shield              {sh['interventions']} interventions in {sh['decisions']} decisions, "
              f"mean |delta a| {sh['mean_delta_a_mps2']:.2f} m/s^2, {sh['infeasible_steps']} infeasible")  # fmt: skip
    else:
        s["shield"] = {"mode": "off"}
    meta = getattr(policy, "meta", None) or getattr(getattr(policy, "actor", None), "metadata", None) or {}
    extra = {"label": args.label} if args.label else {}
    if args.actions != "mean":  # absent: the mean (every evaluation before the option, and the default)
        extra["actions"] = args.actions
        extra["worlds"] = args.worlds  # sampled draws depend on how many worlds step together
    if meta.get("trained_env_steps") not in (None, ""):
        extra["trained_env_steps"] = int(meta["trained_env_steps"])
    _write_json(
        args.json,
        report.to_json(
            policy=args.policy, scenario=config.scenario, seed=args.seed, uavs=config.n_uavs,
            obstacles=config.n_obstacles, placement=config.obstacle_placement, max_steps=config.max_steps,
            collision_model=config.collision_model, boundary=config.boundary, **extra,
        ),
    )  # fmt: skip
    return 0


# -- replicate -----------------------------------------------------------------------------------
def cmd_replicate(args: argparse.Namespace) -> int:
    from swarmnav.train.replicate import SYSTEMS, replicate

    names = [s.name for s in SYSTEMS]
    unknown = sorted(set(args.only or []) - set(names))
    if unknown:
        raise SwarmnavError(f"--only: unknown system(s) {', '.join(unknown)}; choose from {', '.join(names)}")
    replicate(args.runs, args.out, args.only, seed=args.seed)
    print(f"done: evaluations in {args.out}; `swarmnav table --runs {args.out} --out docs/RESULTS.md` writes Table 2")
    return 0


# -- gate ----------------------------------------------------------------------------------------
def cmd_gate(args: argparse.Namespace) -> int:
    from swarmnav.train.gate import gate_rows, gate_table, plot_gate, run_gate, write_gate_table

    if not args.report:
        print(f"gate: the winning collision model is {run_gate(args.out)}")
    rows = gate_rows(args.out)
    if args.table:
        write_gate_table(rows, args.table)
        print(f"wrote the gate's table into {args.table}")
    else:
        print(gate_table(rows))
    if args.plot:
        print(f"wrote {plot_gate(args.out, args.plot)}")
    return 0


# -- bench ---------------------------------------------------------------------------------------
def cmd_bench(args: argparse.Namespace) -> int:
    from swarmnav.runtime.benchmark import print_table, write_json

    if args.target == "report":
        from swarmnav.runtime.bench_report import write_benchmark_report

        print(f"wrote {write_benchmark_report(args.folder, args.out)}")
        return 0
    if args.target == "world":
        from swarmnav.sim_hil.bench import bench_world

        figures = bench_world(args.scenario, seconds=args.seconds)
        rows = [
            {"form": "single world", "worlds": 1, "env_steps_per_s": figures["single_world_steps_per_s"]},
            {
                "form": "batched",
                "worlds": figures["batched_worlds"],
                "env_steps_per_s": figures["batched_env_steps_per_s"],
            },
        ]
        print_table(f"world steps/s ({figures['scenario']}: {figures['uavs']} UAVs, {figures['obstacles']} obstacles, "
                    "graph observations included, one process)", rows, ["form", "worlds", "env_steps_per_s"])  # fmt: skip
    elif args.target == "train":
        from swarmnav.train.bench import bench_train

        for flag, value in (("--update-procs", args.update_procs), ("--rollout-procs", args.rollout_procs)):
            if value is not None and args.algo not in ("ec-informappo", "informappo"):
                raise SwarmnavError(f"bench train {flag} applies to ec-informappo and informappo, not {args.algo}")
        figures = bench_train(args.algo, args.seconds, args.scenario, compile=args.compile, threads=args.torch_threads,
                              update_procs=args.update_procs, rollout_procs=args.rollout_procs)  # fmt: skip
        cost = figures.get("actor_cost")  # the graph actor's; the baselines have none
        if cost:
            cost_rows = [{"form": form, **cost[form]} for form in ("factorised", "literal")]
            print_table(f"actor cost per agent (torch, {cost['torch_threads']} threads, batch {cost['batch']}, K={cost['k']})",
                        cost_rows, ["form", "forward_us_per_agent", "forward_backward_us_per_agent"])  # fmt: skip
        rows = [{"form": "eager", **figures}] + ([{"form": "compiled", **figures["compiled"]}] if args.compile else [])
        if args.update_procs is not None:
            form = ("compiled" if args.compile else "eager") + f", update in {args.update_procs} processes"
            rows.append({"form": form, **figures["shared"]})
        if args.rollout_procs is not None:
            rows.append({"form": f"{rows[-1]['form']}, worlds in {args.rollout_procs} processes", **figures["parallel"]})
        print_table("training throughput (rollouts and updates together)", rows,
                    ["form", "updates", "env_steps", "env_steps_per_s", "rollout_s", "update_s", "projected_5m_min"])  # fmt: skip
    elif args.target == "runtime":
        from swarmnav.runtime.bench import bench_runtime

        if not args.onnx:
            raise SwarmnavError("bench runtime needs --onnx PATH")
        figures = bench_runtime(args.onnx[0], ticks=args.calls)
        parts = ("", "_graph", "_inference", "_inference_bound", "_inference_in_tick", "_shield", "_shield_acting",
                 "_shield_off")  # fmt: skip
        key = {("swarm", "_inference"): "inference"}  # the issue's name for the swarm's bare onnxruntime call
        rows = [{"mode": f"{m}{part.replace('_', ' ')}", **figures[key.get((m, part), f"{m}{part}")]}
                for m in ("swarm", "one_vehicle") for part in parts if key.get((m, part), f"{m}{part}") in figures]  # fmt: skip
        print_table(f"runtime tick ({figures['uavs']} UAVs, 45 obstacles: graph + inference + shield + safety, one thread), "
                    "and on each tick's inputs: the graph build, the bare onnxruntime call (session.run; bound: the "
                    "tick's I/O-bound call), the tick's own actor call, the shield, "
                    "the shield acting "
                    "(every UAV at v_max and full thrust at its nearest obstacle), the tick without the shield",
                    rows, ["mode", "median_us", "p90_us", "p99_us", "samples", "interventions"])  # fmt: skip
        for m in ("swarm", "one_vehicle"):
            print(f"{m}: " + ", ".join(f"{k} {v:.2f}" for k, v in figures[f"{m}_ratios"].items()))
    elif args.target == "e2e":
        from swarmnav.sim_hil.bench_e2e import bench_e2e

        rows = []
        figures = {"runs": []}
        # the issue's two conditions unless told: 5 UAVs at 50 Hz among hard's 45 obstacles, 50 at 20 Hz among none
        # (45 obstacles leave no room for 50 targets)
        sizes = [(5, 50.0), (50, 20.0)] if args.uavs is None else [(args.uavs, args.rate or (50.0 if args.uavs <= 10 else 20.0))]
        for uavs, rate in sizes:
            obstacles = None if uavs <= 20 else 0
            run = bench_e2e(args.onnx[0] if args.onnx else None, uavs=uavs, rate_hz=rate, obstacles=obstacles,
                            episodes=args.episodes, bridges=args.bridges)  # fmt: skip
            figures["runs"].append(run)
            rows.append({"uavs": uavs, "rate_hz": rate, "bridge_procs": run["bridge_processes"],
                         "floor_median_ms": run["floor"]["median_us"] / 1000, "median_ms": run["latency"]["median_us"] / 1000,
                         "floor_p99_ms": run["floor"]["p99_us"] / 1000, "p99_ms": run["latency"]["p99_us"] / 1000,
                         "samples": run["latency"]["samples"],
                         "runtime_cpu_pct": run["cpu_pct_of_one_core"]["runtime"],
                         "bridges_cpu_pct": run["cpu_pct_of_one_core"]["bridges_total"],
                         "vehicles_cpu_pct": run["cpu_pct_of_one_core"]["vehicles_process"]})  # fmt: skip
        if len(figures["runs"]) == 1:
            figures.update(figures["runs"][0])  # one size: its figures at the top (floor.*, latency.*)
        print_table("end to end: vehicle sends LOCAL_POSITION_NED -> bridge -> Zenoh -> runtime -> Zenoh -> bridge -> "
                    "setpoint at the vehicle; the floor: the same hops with an echo for the runtime",
                    rows, list(rows[0]))  # fmt: skip
    elif args.target == "scale":
        from swarmnav.sim_hil.bench_scale import bench_scale

        figures = bench_scale(args.onnx[0] if args.onnx else None)
        print_table("zero-shot at scale: swarmnav eval beside swarmnav sil (lockstep), same seeds", figures["rows"],
                    list(figures["rows"][0]))  # fmt: skip
    elif args.target == "actor":
        from swarmnav.export.bench import bench_actor

        if not args.onnx:
            raise SwarmnavError("bench actor needs --onnx PATH (and optionally --torch PATH.pt to compare)")
        figures = bench_actor(args.onnx, args.torch, calls=args.calls)
        print_table("actor latency per call (one intra-op thread)", figures["rows"],
                    ["model", "runtime", "batch", "parameters", "median_us", "p99_us"])  # fmt: skip
    else:
        raise SwarmnavError(f"unknown benchmark {args.target!r}")
    if args.note:
        figures["note"] = args.note
    write_json(args.json, args.target, figures)
    return 0


# -- train ---------------------------------------------------------------------------------------
def _trainer_class(algo: str | None):
    if algo in ("rmaddpg", "rmatd3"):
        from swarmnav.train.offpolicy import OffPolicyTrainer

        return OffPolicyTrainer
    if algo == "rmappo":
        from swarmnav.train.rmappo import RMAPPOTrainer

        return RMAPPOTrainer
    from swarmnav.train.mappo import MAPPOTrainer

    return MAPPOTrainer


def train_configs() -> dict[str, type]:
    """Each algorithm's config class (its fields are the options of `swarmnav train --algo ALGO`)."""
    from swarmnav.train.baseline_config import BASELINE_CONFIGS
    from swarmnav.train.config import GRAPH_ALGORITHMS, MAPPOConfig

    return {**dict.fromkeys(GRAPH_ALGORITHMS, MAPPOConfig), **BASELINE_CONFIGS}


def _options_of(algo: str, values: dict) -> None:
    """Refuse, in one line, an option that ``algo``'s config does not have."""
    from swarmnav.train.options import leaf_fields

    configs = train_configs()
    for name in values:
        if name not in leaf_fields(configs[algo]):
            whose = ", ".join(a for a, cls in configs.items() if name in leaf_fields(cls))
            raise SwarmnavError(f"{typed.flag_of(name)} is an option of {whose}, not {algo}")


def train_config(args: argparse.Namespace):
    """The algorithm's config with the defaults of its dataclass, overridden only where the user said so."""
    from swarmnav.train.options import build

    values, algo = typed.config_values(args), run_option(args, "algo")
    _options_of(algo, values)
    config = build(train_configs()[algo], algo=algo, **values)
    return fine_tune_config(config, config.init_from) if values.get("init_from") else config


def fine_tune_config(config, init_from: str):
    """The run's config, recording the checkpoint it starts from (`--init-from`) and the steps that one had trained."""
    from swarmnav.train.checkpoint import load_checkpoint
    from swarmnav.train.config import MAPPOConfig
    from swarmnav.train.mappo import TRAINING_KIND

    if not isinstance(config, MAPPOConfig):
        raise SwarmnavError(f"--init-from fine-tunes ec-informappo or informappo, not {config.algo}")
    if not Path(init_from).is_file():
        raise SwarmnavError(f"--init-from {init_from}: no such file (a run's checkpoint.pt)")
    ckpt = load_checkpoint(init_from, kind=TRAINING_KIND)
    steps = int(ckpt["config"].get("init_env_steps", 0)) + int(ckpt["progress"]["env_steps"])
    return dataclasses.replace(config, init_from=str(init_from), init_env_steps=steps)


TRAIN_RUN_DEFAULTS = {"algo": "ec-informappo", "curriculum": "cl", "scenario": "hard", "steps": 5_000_000, "seed": 0,
                      "placement": DEFAULT_PLACEMENT, "uavs": None}  # fmt: skip  # uavs None: the scenario's own


def run_option(args: argparse.Namespace, name: str):
    """A `swarmnav train` run-shape flag's value: the one given, else its default (TRAIN_RUN_DEFAULTS)."""
    value = getattr(args, name)
    return TRAIN_RUN_DEFAULTS[name] if value is None else value


def resume_shape_changes(args: argparse.Namespace, run: dict) -> list[str]:
    """The run-shape flags given with --resume (algorithm, curriculum, scenario, steps, seed, UAVs, placement) whose
    value is not the run's, as "--flag value (the run's: value)"; ``run`` is the checkpoint (runner.checkpoint_run).
    The curriculum's flags are judged by the stages they make, so `--scenario` beside `--curriculum cl` changes
    nothing, as when the run started."""
    from swarmnav.sim_hil.scenario import scenario_config
    from swarmnav.train.config import curriculum_preset
    from swarmnav.train.runner import placement_of

    stages = [(scenario, int(steps)) for scenario, steps in run["curriculum"]]
    have = {"algo": run["algo"], "curriculum": run["curriculum_name"], "seed": run["seed"], "placement": placement_of(run),
            "uavs": run["n_uavs"] or scenario_config(stages[-1][0]).n_uavs}  # fmt: skip
    given = {name: getattr(args, name) for name in TRAIN_RUN_DEFAULTS if getattr(args, name) is not None}
    changed = [f"--{name} {given[name]} (the run's: {have[name]})" for name in have if given.get(name, have[name]) != have[name]]
    if not changed and given.keys() & {"curriculum", "scenario", "steps"}:
        steps = given.get("steps", sum(n for _, n in stages))
        made = curriculum_preset(have["curriculum"], given.get("scenario", stages[-1][0]), steps).stages
        if [(s.scenario, s.env_steps) for s in made] != stages:
            flags = " ".join(f"--{name} {given[name]}" for name in ("scenario", "steps") if name in given)
            changed.append(f"{flags} (the run's stages: {', '.join(f'{s} {n:,}' for s, n in stages)})")
    return changed


def resume_overrides(args: argparse.Namespace, stored) -> dict:
    """The options a resumed run changes: only how fast it goes (torch threads, device, compile, processes), never what
    it learns. An option given with the value the run has is fine (the start's command line with --resume); one that
    would change what it learns is refused in one line rather than ignored."""
    from swarmnav.train.options import flat_options, leaf_fields

    values = typed.config_values(args)
    _options_of(stored.algo, values)
    leaves, have = leaf_fields(type(stored)), flat_options(stored)
    changed = [f"{typed.flag_of(name)} {value} (the run's: {have[name]})" for name, value in values.items()
               if not leaves[name].meta("speed") and value != have[name]]  # fmt: skip
    if changed:
        speed = ", ".join(typed.flag_of(n) for n, leaf in leaves.items() if leaf.meta("speed"))
        raise SwarmnavError(f"{'; '.join(changed)} with --resume: a resumed run keeps the options it started with; it "
                            f"may change only {speed}")  # fmt: skip
    return {name: value for name, value in values.items() if leaves[name].meta("speed")}


def cmd_train(args: argparse.Namespace) -> int:
    from swarmnav.train.config import curriculum_preset

    out = Path(args.out)
    if args.resume:
        if not (out / "checkpoint.pt").exists():
            raise SwarmnavError(f"{out}: nothing to resume (no checkpoint.pt); drop --resume to start a run")
        from swarmnav.train.runner import checkpoint_algo, checkpoint_config, checkpoint_run

        algo = checkpoint_algo(out / "checkpoint.pt")
        if algo not in train_configs():
            raise SwarmnavError(f"{out / 'checkpoint.pt'}: not a swarmnav training checkpoint")
        changed = resume_shape_changes(args, checkpoint_run(out / "checkpoint.pt"))
        if changed:
            raise SwarmnavError(f"{'; '.join(changed)} with --resume: a resumed run keeps the algorithm, curriculum, "
                                "steps, seed, UAVs and placement it started with")  # fmt: skip
        overrides = resume_overrides(args, train_configs()[algo].from_dict(checkpoint_config(out / "checkpoint.pt")))
        trainer = _trainer_class(algo).resume(out, **overrides)
        notes = ", ".join(f"{typed.flag_of(name)} {value}" for name, value in overrides.items())
        print(f"resuming {out} at {trainer.progress.env_steps:,} env steps" + (f" ({notes})" if notes else ""))
    else:
        if (out / "checkpoint.pt").exists():
            raise SwarmnavError(f"{out} already holds a run: pass --resume to continue it, or choose another --out")
        config = train_config(args)
        algo, name, seed = run_option(args, "algo"), run_option(args, "curriculum"), run_option(args, "seed")
        curriculum = curriculum_preset(name, run_option(args, "scenario"), run_option(args, "steps"))
        trainer = _trainer_class(algo)(config, curriculum, seed, out, n_uavs=args.uavs, placement=run_option(args, "placement"))
        init_from = typed.config_values(args).get("init_from")  # only the graph algorithms' (train_config refuses others)
        if init_from:
            trainer.load_networks(init_from)
        stages = ", ".join(f"{s.scenario} {s.env_steps:,}" for s in curriculum.stages)
        start = f" from {init_from} ({config.init_env_steps:,} env steps)" if init_from else ""
        print(f"training {algo} curriculum {name} ({stages}) seed {seed}{start} -> {out}")
    try:
        actor = trainer.train(progress_bar=not args.quiet)
    finally:
        trainer.close()
    print(f"wrote {actor}")
    return 0


def cmd_curves(args: argparse.Namespace) -> int:
    from swarmnav.train.curves import plot_training_curves

    print(f"wrote {plot_training_curves(args.runs, args.out, by_scenario=args.by_scenario)}")
    return 0


def cmd_table(args: argparse.Namespace) -> int:
    from swarmnav.sim_hil.results import write_results_table

    print(f"wrote {write_results_table(args.runs, args.out)}")
    return 0


def cmd_runs(args: argparse.Namespace) -> int:
    from swarmnav.train.runs import write_runs_table

    table = write_runs_table(args.manifest, args.out)
    print(f"wrote the runs table into {args.out}" if args.out else table)
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    from swarmnav.train.runs import compare_evaluations

    c = compare_evaluations(args.a, args.b, args.flips, args.seed)
    print(f"{c['episodes']} shared episodes ({c['scenario']}, seeds {c['first_seed']}-{c['last_seed']})")
    print(f"  A {args.a}: success {c['a_success']:.2f} %")
    print(f"  B {args.b}: success {c['b_success']:.2f} %")
    print(f"  B - A: {c['b_minus_a_points']:+.2f} points; episodes B better {c['b_better']}, worse {c['b_worse']}, "
          f"same {c['same']}; sign-flip p = {c['p']:.3g} ({c['flips']:,} flips)")  # fmt: skip
    return 0


# -- export --------------------------------------------------------------------------------------
def cmd_distill(args: argparse.Namespace) -> int:
    from swarmnav.export.distill import distill
    from swarmnav.export.distill_config import DistillConfig

    print(f"wrote {distill(args.teacher, args.out, DistillConfig(**typed.config_values(args)))}")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from swarmnav.export.onnx_export import export_onnx, require_actor_checkpoint

    require_actor_checkpoint(args.policy)
    evaluation = None
    if args.evaluation:
        try:
            evaluation = json.loads(Path(args.evaluation).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise SwarmnavError(f"{args.evaluation}: not a readable evaluation JSON ({exc})") from None
        evaluation = {k: v for k, v in evaluation.items() if k != "per_episode"}
    print(f"wrote {export_onnx(args.policy, args.out, evaluation)}")
    return 0


def cmd_inspect(args: argparse.Namespace) -> int:
    from swarmnav.runtime.actor import OnnxActor

    actor = OnnxActor(args.onnx)
    print(f"{args.onnx}:")
    for key, value in sorted(actor.metadata.items()):
        print(f"  {key}: {value}")
    return 0


def cmd_parity(args: argparse.Namespace) -> int:
    from swarmnav.export.parity import parity_report

    report = parity_report(args.policy, args.onnx, episodes=args.episodes, observations=args.observations)
    print(f"open loop: {report['observations']:,} observations, max |diff| {report['max_abs_diff']:.2e}, "
          f"mean |diff| {report['mean_abs_diff']:.2e} m/s^2 (max {report['max_abs_diff_normalised_action']:.2e} in "
          f"action units; torch float32 vs float64: {report['torch_float32_vs_float64_max_abs_diff']:.2e} m/s^2)")  # fmt: skip
    for scenario, r in report["closed_loop"].items():
        print(f"closed loop {scenario}: torch {r['torch_success_rate']:.1f}% onnx {r['onnx_success_rate']:.1f}% "
              f"success, {r['differing_episodes']} of {r['episodes']} episodes differ")  # fmt: skip
    _write_json(args.json, report)
    return 0


# -- flight: bridge, vehicles, runtime ---------------------------------------------------------
def cmd_bridge(args: argparse.Namespace) -> int:
    from swarmnav.bridge.mavlink_bridge import run_bridge

    if (args.vehicle is None) == (args.vehicles is None):
        raise SwarmnavError("bridge needs exactly one of --vehicle ID (one vehicle, the onboard default) or --vehicles "
                            "1-50 (many simulated vehicles from one process)")  # fmt: skip
    if args.vehicles is not None:
        from swarmnav.bridge.host_bridge import run_host_bridge

        if args.mavlink is not None:
            raise SwarmnavError("--mavlink names one vehicle's link: with --vehicles, vehicle i listens on "
                                "--mavlink-port-base + i - 1 (PX4 SITL's numbering)")  # fmt: skip
        return run_host_bridge(
            args.vehicles, swarm=args.swarm, zenoh_config=args.zenoh_config, zenoh_port=args.zenoh_port,
            mavlink_port_base=args.mavlink_port_base, duration_s=args.duration, limits_path=args.limits, keys=args.keys,
            mavlink_bind=args.mavlink_bind, setpoint_rate_hz=args.setpoint_rate, origin_ned=tuple(args.origin_ned),
            arm_and_offboard=not args.no_arm, resume_after_link_loss=args.resume_after_link_loss,
            telemetry_rate_hz=args.telemetry_rate, on_exit=args.on_exit, accept_mavlink1=args.accept_mavlink1,
        )  # fmt: skip
    return run_bridge(
        vehicle=args.vehicle, mavlink=args.mavlink, swarm=args.swarm, zenoh_config=args.zenoh_config,
        zenoh_port=args.zenoh_port, setpoint_rate_hz=args.setpoint_rate, origin_ned=tuple(args.origin_ned),
        arm_and_offboard=not args.no_arm, duration_s=args.duration, limits_path=args.limits,
        resume_after_link_loss=args.resume_after_link_loss, telemetry_rate_hz=args.telemetry_rate, on_exit=args.on_exit,
        keys=args.keys, mavlink_bind=args.mavlink_bind, accept_mavlink1=args.accept_mavlink1,
    )  # fmt: skip


def cmd_vehicles(args: argparse.Namespace) -> int:
    from swarmnav.sim_hil.vehicles import run_vehicles

    return run_vehicles(
        scenario=args.scenario, seed=args.seed, uavs=args.uavs, obstacles=args.obstacles, clock=args.clock,
        position_rate_hz=args.position_rate, duration_s=args.duration, episodes=args.episodes, placement=args.placement,
        start=args.start, limits_path=args.limits, speed_factor=args.speed_factor, keys=args.keys,
    )  # fmt: skip


def cmd_fly(args: argparse.Namespace) -> int:
    from swarmnav.runtime.fly import run_fly

    if (args.vehicle is None) == (not args.swarm):
        raise SwarmnavError("fly needs exactly one of --vehicle ID (onboard, one vehicle) or --swarm (all vehicles)")
    return run_fly(args.onnx, args.mission, args.vehicle, args.rate, args.trigger, args.zenoh_config, args.zenoh_port,
                   args.duration, geofence=not args.no_geofence, round_timeout_s=args.round_timeout,
                   limits_path=args.limits, mission_wait_s=args.mission_wait, keys=args.keys,
                   shield=args.shield)  # fmt: skip


def cmd_sil(args: argparse.Namespace) -> int:
    from swarmnav.sim_hil.sil import run_sil

    return run_sil(args.policy, args.scenario, args.episodes, args.seed, args.clock, args.deployment, args.json, args.plot,
                   args.uavs, args.obstacles, progress=not args.quiet, geofence=not args.no_geofence,
                   placement=args.placement, limits_path=args.limits, secure=not args.insecure, shield=args.shield,
                   bridges=args.bridges)  # fmt: skip


def cmd_keys_init(args: argparse.Namespace) -> int:
    from swarmnav.runtime.keys import init_keys

    keys = init_keys(args.dir, swarm=args.swarm, vehicles=args.vehicles, valid_days=args.days)
    print(f"keys of swarm {keys.swarm} in {keys.folder}: a certificate authority, {len(keys.nodes)} nodes "
          f"({', '.join(keys.nodes)}) with their Zenoh configs, MAVLink signing keys for vehicles "
          f"{', '.join(map(str, keys.vehicles))}. Give each host only its nodes' folders and ca.pem; keep ca.key "
          "off the vehicles.")  # fmt: skip
    return 0


def _vehicle_ids(text: str) -> list[int]:
    from swarmnav.runtime.keys import parse_vehicles

    try:
        return parse_vehicles(text)
    except SwarmnavError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def cmd_router(args: argparse.Namespace) -> int:
    from swarmnav.runtime.zenoh_session import run_router

    return run_router(args.keys, args.listen, args.zenoh_config, args.duration)


# -- the parser ----------------------------------------------------------------------------------
def _instead_of_set(pair: str | None) -> str:
    """What `--set KEY=VALUE` is now: the option's own flag."""
    key, _, value = (pair or "").partition("=")
    if key:
        return f"use {typed.flag_of(key.strip())} {value}".rstrip() + " (every option is its own flag, see swarmnav train --help)"
    return "every option is its own flag, e.g. --entropy-coef 0 (see swarmnav train --help)"


def build_parser() -> argparse.ArgumentParser:
    parser = typed.OneLineParser(prog="swarmnav", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("world", help="generate a scenario, print it, draw it, write its mission")
    _add_world_args(p)
    p.add_argument("--seed", type=typed.seed, default=0)
    p.add_argument("--plot", metavar="PNG", help="draw the scenario in 3D")
    p.add_argument("--mission-out", metavar="JSON", help="write the scenario as a mission file")
    p.add_argument("--swarm", default="swarm0", help="swarm name written into the mission")
    p.add_argument("--stats", type=typed.int_in(0, 1_000_000), metavar="N", default=0,
                   help="print neighbourhood statistics over N scenarios (how K was chosen)")  # fmt: skip
    p.add_argument("--reachability", type=typed.int_in(0, 1_000_000), metavar="N", default=0,
                   help="share of UAVs whose target can be reached around the obstacles, over N scenarios "
                   "from --seed")  # fmt: skip
    p.add_argument("--margin", type=typed.float_in(0.0, 1.0), default=0.0,
                   help="extra clearance (m) the --reachability paths keep")  # fmt: skip
    p.set_defaults(func=cmd_world)

    p = sub.add_parser("eval", help="evaluate a policy with the paper's metrics")
    p.add_argument("--policy", required=True, help="scripted:goto, scripted:apf, PATH.pt or PATH.onnx")
    _add_world_args(p)
    p.add_argument("--episodes", type=typed.int_in(1, 10_000_000), default=200)
    p.add_argument("--max-steps", type=typed.int_in(1, 1_000_000),
                   help="episode length in steps (the paper's, and the default: 100); a diagnostic")  # fmt: skip
    p.add_argument("--collision-model", choices=COLLISION_MODELS, default="crash",
                   help="crash: a UAV is out at its first collision (the paper's world); fly-on: it flies on "
                        "(docs/WORLD.md)")  # fmt: skip
    p.add_argument("--boundary", choices=BOUNDARIES, default="collision",
                   help="the arena walls: a collision (default) or a stop without penalty")  # fmt: skip
    p.add_argument("--seed", type=typed.seed, default=1_000_000, help="episode i flies scenario seed + i")
    p.add_argument("--worlds", type=typed.int_in(1, 4096), default=32,
                   help="worlds stepped in parallel (does not change results with mean actions)")  # fmt: skip
    p.add_argument("--json", metavar="PATH", help="write the metrics and per-episode outcomes")
    p.add_argument("--label", help="row name in the results table (e.g. EC-InforMAPPO-CL)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--shield", choices=SHIELD_MODES, default="off",
                   help="cbf: every action through the runtime's safety shield (docs/FLIGHT.md); off: the policy")  # fmt: skip
    p.add_argument("--actions", choices=ACTION_MODES, default="mean",
                   help="mean: the deterministic action, as the exported actor flies (default); sample: a graph actor "
                        "checkpoint's training draws a = tanh(u), u ~ N(mu, std), seeded by --seed (and --worlds)")  # fmt: skip
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("bench", help="speed benchmarks: world, train")
    p.add_argument("target", choices=("world", "train", "actor", "runtime", "e2e", "scale", "report"))
    p.add_argument("--folder", default="docs/bench", help="bench report: folder of benchmark JSONs")
    p.add_argument("--out", default="docs/BENCHMARKS.md", help="bench report: markdown to write")
    p.add_argument("--note", default="", help="a note stored with the figures (e.g. what else was running)")
    p.add_argument("--onnx", nargs="+", default=[], help="bench actor: exported actors to time")
    p.add_argument("--torch", nargs="*", default=[], help="bench actor: checkpoints to time in torch eager")
    p.add_argument("--calls", type=typed.int_in(1, 10_000_000), default=5000, help="bench actor: timed calls per configuration")
    p.add_argument("--scenario", choices=SCENARIOS, default="hard")
    p.add_argument("--algo", default="ec-informappo")
    p.add_argument("--seconds", type=typed.float_in(0.0, 86400.0, low_open=True), default=10.0,
                   help="rough time budget of the measurement")  # fmt: skip
    p.add_argument("--compile", action="store_true",
                   help="bench train: also time torch.compile with the fused Adam, side by side with eager")  # fmt: skip
    p.add_argument("--torch-threads", type=typed.int_in(1, 256), default=None,
                   help="bench train: torch threads, as train's --torch-threads (default: the config's, 1)")  # fmt: skip
    p.add_argument("--update-procs", type=typed.positive_int, default=None, metavar="N",
                   help="bench train: also time the update in N processes (2: critic in a second one), side by side")  # fmt: skip
    p.add_argument("--rollout-procs", type=typed.positive_int, default=None, metavar="N",
                   help="bench train: also time that configuration with the worlds in N processes, side by side")  # fmt: skip
    p.add_argument("--uavs", type=typed.uav_count, default=None,
                   help="bench e2e: this many UAVs (default: 5 at 50 Hz, then 50 at 20 Hz)")  # fmt: skip
    p.add_argument("--rate", type=typed.float_in(1.0, 250.0, unit=" Hz"), default=None,
                   help="bench e2e: LOCAL_POSITION_NED rate (default 50 Hz up to 10 UAVs, 20 Hz above)")  # fmt: skip
    p.add_argument("--episodes", type=typed.int_in(1, 1000), default=2, help="bench e2e: episodes of 10 s, floor and loop each")
    p.add_argument("--bridges", choices=("auto", "per-vehicle", "host"), default="auto",
                   help="bench e2e: a bridge process per vehicle, host bridges (bridge/host_bridge.py), auto as sil")  # fmt: skip
    p.add_argument("--json", metavar="PATH", help="write the figures (units in the key names) and the machine")
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser("train", help="train EC-InforMAPPO / InforMAPPO (or a baseline) over a curriculum", allow_abbrev=False,
                       description="Every option of the algorithm's config (train/config.py, train/baseline_config.py) "
                       "is a flag of its own name, --field-name; docs/TRAINING.md explains each choice.")  # fmt: skip
    # The run's shape: defaults None so that --resume can tell a flag given from one left out (TRAIN_RUN_DEFAULTS)
    p.add_argument("--algo", choices=("ec-informappo", "informappo", "rmappo", "rmaddpg", "rmatd3"),
                   help="the paper's method, or a baseline of docs/BASELINES.md (its config's options follow; "
                   "default: ec-informappo)")  # fmt: skip
    p.add_argument("--curriculum", choices=("cl", "cl-3m-2m", "none"), help="default: cl")
    p.add_argument("--scenario", choices=SCENARIOS, help="the scenario of --curriculum none (default: hard)")
    p.add_argument("--steps", type=typed.int_in(1, 10**12), help="env steps over the whole curriculum (default: 5000000)")
    p.add_argument("--seed", type=typed.seed, help="default: 0")
    p.add_argument("--uavs", type=typed.uav_count, help="default: the scenario's (5)")
    p.add_argument("--placement", choices=PLACEMENTS,
                   help=f"obstacle placement of the training worlds (default: {DEFAULT_PLACEMENT}, docs/WORLD.md)")  # fmt: skip
    p.add_argument("--out", required=True, help="run folder: logs, checkpoints, the final actor.pt")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out from its checkpoint (it may change only the speed options: "
                   "--torch-threads, --device, --compile, --update-procs, --rollout-procs; the run's other flags may "
                   "be repeated with the run's values)")  # fmt: skip
    p.add_argument("--quiet", action="store_true")
    typed.add_config_options(p.add_argument_group("options of the algorithm's config"), train_configs(), skip=("algo",))
    for old, new in (("--heads", "--attention-heads"), ("--worlds", "--n-worlds"), ("--threads", "--torch-threads")):
        typed.refuse_flag(p, old, f"use {new} (every option is spelt as its config field)")
    typed.refuse_flag(p, "--set", _instead_of_set)
    typed.refuse_flag(p, "--stall-horizon-s", "the stall memory left swarmnav (measured unused, docs/TRAINING.md)")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("distill", help="DAgger-distil a trained actor into a smaller student", allow_abbrev=False)
    p.add_argument("--teacher", required=True, help="teacher checkpoint (.pt)")
    p.add_argument("--out", required=True, help="student checkpoint to write (.pt)")
    from swarmnav.export.distill_config import DistillConfig

    typed.add_config_options(p.add_argument_group("options of the distillation (export/distill_config.py)"),
                             {"distill": DistillConfig})  # fmt: skip
    typed.refuse_flag(p, "--hidden", "use --hidden-dim")
    typed.refuse_flag(p, "--layers", "use --gnn-layers")
    p.set_defaults(func=cmd_distill)

    p = sub.add_parser("export", help="export an actor checkpoint to ONNX with its contract inside")
    p.add_argument("--policy", required=True, help="actor checkpoint (.pt), teacher or student")
    p.add_argument("--out", required=True, help="ONNX file to write")
    p.add_argument("--evaluation", help="evaluation JSON whose summary goes into the model's metadata")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("inspect", help="print an exported actor's metadata")
    p.add_argument("onnx")
    p.set_defaults(func=cmd_inspect)

    p = sub.add_parser("parity", help="prove torch and ONNX agree, open and closed loop")
    p.add_argument("--policy", required=True)
    p.add_argument("--onnx", required=True)
    p.add_argument("--episodes", type=typed.int_in(0, 10_000_000), default=200,
                   help="closed-loop episodes per scenario (0 to skip)")  # fmt: skip
    p.add_argument("--observations", type=typed.int_in(1, 10_000_000), default=10_200, help="recorded open-loop observations")
    p.add_argument("--json", metavar="PATH")
    p.set_defaults(func=cmd_parity)

    p = sub.add_parser("bridge", help="MAVLink <-> Zenoh bridge for one vehicle (PX4 SITL conventions)")
    p.add_argument("--vehicle", type=typed.system_id, default=None, help="MAVLink system id of the vehicle (1-254)")
    p.add_argument("--vehicles", type=_vehicle_ids, default=None, metavar="IDS",
                   help="bridge these vehicles (1-50, 1,2,7) from one process: a simulated swarm on one host "
                        "(docs/BRIDGE.md); each keeps its own link, endpoint lock, signing key and setpoint filter")  # fmt: skip
    p.add_argument("--mavlink-port-base", type=typed.port, default=14540,
                   help="--vehicles: vehicle i listens on this port + i - 1 (default 14540, PX4 SITL's)")  # fmt: skip
    p.add_argument("--mavlink", default=None, help="pymavlink connection (default udpin://127.0.0.1:14540+id-1)")
    p.add_argument("--mavlink-bind", metavar="HOST", default="127.0.0.1",
                   help="where a UDP link listens when --mavlink names no host (default 127.0.0.1, this host only; "
                        "0.0.0.0: every interface)")  # fmt: skip
    p.add_argument("--accept-mavlink1", action="store_true",
                   help="read MAVLink 1 frames too (default: refused and counted; never with --keys, MAVLink 1 cannot "
                        "be signed)")  # fmt: skip
    p.add_argument("--swarm", default="swarm0")
    p.add_argument("--zenoh-config", default=None, help="json5 Zenoh config (default: peer mode on loopback)")
    p.add_argument("--zenoh-port", type=typed.port, default=None, help="loopback hub port (default 7447 or $SWARMNAV_ZENOH_PORT)")
    p.add_argument("--keys", metavar="DIR", default=None,
                   help="the swarm's keys (swarmnav keys init): join as bridge-ID over mutual TLS with access control "
                        "and sign MAVLink with the vehicle link's key (default: unauthenticated)")  # fmt: skip
    p.add_argument("--setpoint-rate", default=20.0,
                   type=typed.float_in(10.0, 1000.0, unit=" Hz", what=" (PX4 offboard needs a steady stream)"),
                   help="setpoint stream rate to the vehicle, Hz (10 to 1000)")  # fmt: skip
    p.add_argument("--origin-ned", type=typed.finite_float, nargs=3, default=[0.0, 0.0, 0.0], metavar=("N", "E", "D"),
                   help="the vehicle's local NED origin relative to the arena corner, m")  # fmt: skip
    p.add_argument("--no-arm", action="store_true", help="do not arm and enter offboard (monitor only)")
    p.add_argument("--limits", metavar="FILE", default=None,
                   help="the vehicle's envelope (swarmnav.limits/1 JSON), enforced on every setpoint")  # fmt: skip
    p.add_argument("--resume-after-link-loss", action="store_true",
                   help="re-enter OFFBOARD after the vehicle's link-loss failsafe (default: keep its HOLD)")  # fmt: skip
    p.add_argument("--telemetry-rate", default=50.0, type=typed.float_in(1.0, 250.0, unit=" Hz"),
                   help="LOCAL_POSITION_NED / ATTITUDE rate requested from the vehicle, Hz")  # fmt: skip
    p.add_argument("--on-exit", choices=("land", "hold"), default="land",
                   help="what a stopping bridge leaves a vehicle it flies doing (default: land)")  # fmt: skip
    p.add_argument("--duration", type=typed.duration_s, default=None, help="exit after this many seconds")
    p.set_defaults(func=cmd_bridge)

    p = sub.add_parser("fly", help="the onboard runtime: telemetry in over Zenoh, acceleration setpoints out")
    p.add_argument("--onnx", required=True, help="exported actor (.onnx)")
    p.add_argument("--mission", required=True, help="mission JSON (swarmnav world --mission-out writes one)")
    p.add_argument("--vehicle", type=typed.system_id, default=None, help="fly this one vehicle (its MAVLink system id)")
    p.add_argument("--swarm", action="store_true", help="fly every vehicle of the mission in one process")
    p.add_argument("--rate", type=typed.float_in(0.0, 50.0, low_open=True, unit=" Hz"), default=10.0,
                   help="tick rate, Hz (up to 50)")  # fmt: skip
    p.add_argument("--trigger", choices=("timer", "telemetry"), default="timer",
                   help="tick on the clock, or when every vehicle has reported a new step (lockstep SIL)")  # fmt: skip
    p.add_argument("--round-timeout", type=typed.float_in(0.0, 10.0, low_open=True, unit=" s"), default=None,
                   help="telemetry trigger: tick anyway this long after the last tick if some vehicle has not "
                        "reported (s; default one tick period)")  # fmt: skip
    p.add_argument("--zenoh-config", default=None,
                   help="json5 Zenoh config: where to listen and connect (default: the loopback mesh)")  # fmt: skip
    p.add_argument("--zenoh-port", type=typed.port, default=None)
    p.add_argument("--keys", metavar="DIR", default=None,
                   help="the swarm's keys (swarmnav keys init): join as runtime-ID or runtime-swarm over mutual TLS "
                        "with access control (default: unauthenticated)")  # fmt: skip
    p.add_argument("--duration", type=typed.duration_s, default=None, help="exit after this many seconds")
    p.add_argument("--no-geofence", action="store_true", help="turn the geofence off (step-by-step comparisons only)")
    p.add_argument("--shield", choices=SHIELD_MODES, default="cbf",
                   help="cbf (default): every policy setpoint through the safety shield (docs/FLIGHT.md); off: the "
                        "policy alone")  # fmt: skip
    p.add_argument("--limits", metavar="FILE", default=None,
                   help="the vehicle's limits (swarmnav.limits/1 JSON, runtime/limits.py; default: the simulated "
                        "vehicles')")  # fmt: skip
    p.add_argument("--mission-wait", type=typed.float_in(0.0, 60.0, unit=" s"), default=1.0,
                   help="s to ask the swarm's mission store for the current mission before flying the --mission "
                        "file")  # fmt: skip
    p.set_defaults(func=cmd_fly)

    p = sub.add_parser("vehicles", help="simulated PX4-style MAVLink vehicles flying in the PyBullet world")
    _add_world_args(p)
    p.add_argument("--seed", type=typed.seed, default=0, help="scenario seed (episode i flies seed + i)")
    p.add_argument("--clock", choices=("realtime", "lockstep"), default="realtime")
    p.add_argument("--position-rate", type=typed.float_in(0.0, 1000.0, low_open=True, unit=" Hz"), default=30.0,
                   help="LOCAL_POSITION_NED rate, Hz (PX4's onboard link: 30)")  # fmt: skip
    p.add_argument("--episodes", type=typed.int_in(1, 10_000_000), default=None,
                   help="run as the SIL harness: this many scored episodes from the scenario's starts in the air, "
                        "teleported between episodes (default: free flight until ^C)")  # fmt: skip
    p.add_argument("--start", choices=("ground", "air"), default=None,
                   help="ground: on the floor, disarmed (free flight's default); air: armed in HOLD at the scenario's "
                        "starts (--episodes)")  # fmt: skip
    p.add_argument("--limits", metavar="FILE", default=None, help="the vehicles' envelope (swarmnav.limits/1 JSON)")
    p.add_argument("--speed-factor", type=typed.float_in(0.1, 20.0), default=1.0,
                   help="realtime clock: simulated seconds per wall second (PX4_SIM_SPEED_FACTOR)")  # fmt: skip
    p.add_argument("--keys", metavar="DIR", default=None,
                   help="the swarm's keys (swarmnav keys init): each vehicle signs its MAVLink with its link's key and "
                        "reads only frames signed with it (default: unsigned, as PX4's MAV_SIGN_CFG 0)")  # fmt: skip
    p.add_argument("--duration", type=typed.duration_s, default=None, help="exit after this many seconds")
    p.set_defaults(func=cmd_vehicles)

    p = sub.add_parser("sil", help="software-in-the-loop: the shipped actor flies simulated MAVLink vehicles")
    p.add_argument("--policy", default=None, help="exported actor (default: the shipped policy that flies)")
    _add_world_args(p)
    p.add_argument("--episodes", type=typed.int_in(1, 10_000_000), default=10)
    p.add_argument("--seed", type=typed.seed, default=1_000_000, help="episode i flies scenario seed + i")
    p.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--deployment", choices=("swarm", "per-vehicle"), default="swarm",
                   help="one runtime for the swarm, or one runtime process per vehicle")  # fmt: skip
    p.add_argument("--json", metavar="PATH", help="write the report")
    p.add_argument("--plot", metavar="PNG", help="draw the first episode's trajectories in 3D")
    p.add_argument("--no-geofence", action="store_true",
                   help="fly without the runtime's geofence, to compare step by step with `swarmnav eval`")  # fmt: skip
    p.add_argument("--limits", metavar="FILE", default=None, help="the vehicles' limits, passed to the runtime (fly --limits)")
    p.add_argument("--shield", choices=SHIELD_MODES, default="off",
                   help="the runtime's safety shield, as `swarmnav eval --shield` (the same default, off: the policy "
                        "alone, so that SIL reproduces eval; cbf: docs/FLIGHT.md)")  # fmt: skip
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--insecure", action="store_true",
                   help="run every process unauthenticated, as before keys (default: fresh keys in the log folder, "
                        "docs/SECURITY.md)")  # fmt: skip
    p.add_argument("--bridges", choices=("auto", "per-vehicle", "host"), default="auto",
                   help="one bridge process per vehicle (as onboard), host bridges of 10 vehicles each "
                        "(bridge/host_bridge.py), or auto: host bridges from 10 UAVs on (docs/BRIDGE.md)")  # fmt: skip
    p.set_defaults(func=cmd_sil)

    p = sub.add_parser("keys", help="the swarm's keys: a CA, a certificate and Zenoh config per node, MAVLink signing keys")
    keys_sub = p.add_subparsers(dest="keys_command", required=True)
    k = keys_sub.add_parser("init", help="make a new keys folder (docs/SECURITY.md)")
    k.add_argument("dir", metavar="DIR", help="a new (or empty) folder")
    k.add_argument("--swarm", default="swarm0", help="the swarm's name, as in its missions and Zenoh keys")
    k.add_argument("--vehicles", type=_vehicle_ids, default=[1, 2, 3, 4, 5],
                   help="MAVLink system ids, e.g. 1-5 (the default) or 1,2,7")  # fmt: skip
    k.add_argument("--days", type=typed.int_in(1, 3650), default=365, help="the node certificates' validity, days")
    k.set_defaults(func=cmd_keys_init)

    p = sub.add_parser("router", help="a Zenoh router that joins the swarm's hosts (over mutual TLS with --keys)")
    p.add_argument("--keys", metavar="DIR", default=None, help="the swarm's keys: the router node's certificate and policy")
    p.add_argument("--listen", metavar="ENDPOINT", action="append", default=None,
                   help="an endpoint to listen on, e.g. tls/169.254.10.1:7447 (repeat for several)")  # fmt: skip
    p.add_argument("--zenoh-config", default=None, help="json5 Zenoh config of the router (endpoints, ...)")
    p.add_argument("--duration", type=typed.duration_s, default=None, help="exit after this many seconds")
    p.set_defaults(func=cmd_router)

    p = sub.add_parser("replicate", help="the paper's Table 2: train the seven systems at 5M env steps, evaluate them")
    p.add_argument("--runs", default="runs/table2", help="folder of the training runs (checkpoints, logs)")
    p.add_argument("--out", default="policies/table2", help="folder of the shipped actors and their evaluations")
    p.add_argument("--only", nargs="+", metavar="SYSTEM", help="only these systems (names as in Table 2)")
    p.add_argument("--seed", type=typed.seed, default=0,
                   help="training seed: 0 is Table 2; another goes to <system>-seed<N> and its own rows")  # fmt: skip
    p.set_defaults(func=cmd_replicate)

    p = sub.add_parser("gate", help="the training world's A/B (crash vs fly-on, then three variants), resumable")
    p.add_argument("--out", default="runs/gate", help="folder of the gate's runs and validations")
    p.add_argument("--report", action="store_true", help="only write the table and the curves of what has finished")
    p.add_argument("--table", metavar="MD", help="--report: write the markdown table here (default: print it)")
    p.add_argument("--plot", metavar="PNG", help="--report: the curves of every arm, easy and hard side by side")
    p.set_defaults(func=cmd_gate)

    p = sub.add_parser("curves", help="plot training curves (return, success vs env steps) of runs")
    p.add_argument("runs", nargs="+", help="run folders (each with progress.csv)")
    p.add_argument("--by-scenario", action="store_true", help="one row of plots per scenario trained on")
    p.add_argument("--out", required=True, metavar="PNG")
    p.set_defaults(func=cmd_curves)

    p = sub.add_parser("table", help="regenerate the results table from evaluation JSONs")
    p.add_argument("--runs", required=True, nargs="+", help="folders searched recursively for evaluation JSONs")
    p.add_argument("--out", required=True, metavar="MD")
    p.set_defaults(func=cmd_table)

    p = sub.add_parser("runs", help="the table of training runs (docs/TRAINING.md) from the run folders and policies/runs.json")
    p.add_argument("--manifest", default="policies/runs.json", help="the runs, their recipes and verdicts (JSON)")
    p.add_argument("--out", metavar="MD", default=None, help="write it between the runs markers of this file (default: print)")
    p.set_defaults(func=cmd_runs)

    p = sub.add_parser("compare", help="two evaluations of the same episodes: the difference in success, sign-flip test")
    p.add_argument("a", metavar="A.json", help="`swarmnav eval --json` report")
    p.add_argument("b", metavar="B.json", help="the other policy's report, on the same scenario and seeds")
    p.add_argument("--flips", type=int, default=100_000, help="random sign flips of the test")
    p.add_argument("--seed", type=int, default=0, help="seed of the flips")
    p.set_defaults(func=cmd_compare)
    return parser


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # a bad argument (one line already printed), or --help
        return exc.code if isinstance(exc.code, int) else 2
    try:
        return int(args.func(args) or 0)
    except SwarmnavError as exc:
        print(f"swarmnav: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("swarmnav: interrupted", file=sys.stderr)
        return 130
    except OSError as exc:  # a path that cannot be read or written: the user's to fix, in one line
        print(f"swarmnav: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
