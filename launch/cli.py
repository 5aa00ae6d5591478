"""The `falconet` command (also `python -m launch`): run, sweep, figures, scale, secure-config, replay, baselines,
build-kernels, bench, watch, and the services world, store, agent and router; docs/cli.md lists every command, flag and exit code."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from launch.config import MODES, PRESETS, SENSINGS, SHARINGS, RunConfig, parse_option, parse_param, preset_settings
from wire.cli import DEFAULTS, Exit, add_flag, add_policy_flag, add_zenoh_args

if TYPE_CHECKING:
    from launch.distributed import DistributedOptions


def _add_run_options(p: argparse.ArgumentParser, default_mode: str = "distributed") -> None:
    p.add_argument("domain", help="minefield, herding, traffic or echo")
    p.add_argument("--trials", type=int, default=DEFAULTS.trials, help=f"trials per seed (default {DEFAULTS.trials})")
    p.add_argument("--seeds", type=int, default=1, help="number of seeds (default 1)")
    p.add_argument("--first-seed", type=int, default=0, help="first seed; seeds are consecutive (default 0)")
    p.add_argument(
        "--mode",
        choices=MODES,
        default=default_mode,
        help=f"distributed: every agent its own process over Zenoh; inprocess: one process, no bus "
        f"(default {default_mode})",
    )
    p.add_argument("--sharing", choices=SHARINGS, default="shared", help="policy mapping (default shared)")
    _add_sensing(p)
    p.add_argument(
        "--workers",
        type=int,
        default=1,
        help="inprocess: seeds run in parallel processes (default 1); distributed runs seeds one after another",
    )
    p.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a FieldParams value, parsed as its type, e.g. --param rho=0.2,0.2,0.9 (repeatable)",
    )
    p.add_argument(
        "--option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="domain option, parsed as its type, e.g. --option n_mines=10, --option sheep_model=nearest (repeatable)",
    )
    _add_preset(p)
    p.add_argument("--vehicles", type=int, default=None, help="traffic: team size (default 4)")
    p.add_argument(
        "--record",
        type=int,
        default=0,
        metavar="N",
        help="in-process: save every N-th trial (and the last) as a replay in OUT/replays/",
    )
    p.add_argument("--out", default=None, help="output directory (default results/DOMAIN)")


def _add_sensing(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--sensing",
        "--team",
        dest="sensing",
        choices=SENSINGS,
        default="nam",
        help="herding: the agents' sensing, nam, cat or joint; --team is the same flag (default nam)",
    )


def _add_preset(p: argparse.ArgumentParser) -> None:
    names = "; ".join(f"{name} ({', '.join(sorted(PRESETS[name]))})" for name in PRESETS)
    p.add_argument(
        "--preset",
        action="append",
        default=[],
        metavar="NAME",
        help=f"a named group of --option/--param values, under those given (repeatable; later wins): {names} "
        '(docs/cli.md, "Presets")',
    )


def _domain_options(args: argparse.Namespace) -> dict:
    options = dict(parse_option(args.domain, text) for text in args.option)
    if args.vehicles is not None:
        if args.domain != "traffic":
            raise ValueError("--vehicles is a traffic option")
        options["vehicles"] = args.vehicles
    return options


def _config(args: argparse.Namespace) -> RunConfig:
    preset_options, preset_params = preset_settings(args.preset, args.domain)
    options = {**preset_options, **_domain_options(args)}
    if args.record and args.mode != "inprocess":
        raise ValueError("--record needs --mode inprocess (replays are not recorded over the bus yet)")
    return RunConfig(
        domain=args.domain,
        trials=args.trials,
        seeds=args.seeds,
        first_seed=args.first_seed,
        mode=args.mode,
        sharing=args.sharing,
        sensing=args.sensing,
        workers=args.workers,
        record=args.record,
        out=args.out or f"results/{args.domain}",
        domain_options=options,
        param_overrides={**preset_params, **dict(parse_param(p) for p in args.param)},
    )


def _add_distributed_options(p: argparse.ArgumentParser) -> None:
    add_zenoh_args(
        p,
        run_required=False,
        run_default=None,
        child=False,
        helps={
            "connect": "join this router (e.g. tcp/HOST:7447) instead of embedding one (repeatable)",
            "listen": "endpoint of the embedded router (default: a free port on 127.0.0.1)",
            "zenoh_config": "Zenoh JSON5 config for every process",
            "run": "run name; seed s runs as NAME-s<s> under falconet/NAME-s<s>/ (default falconet-<random>)",
            "log_level": "logging level of the child processes, whose logs are files (default INFO, or $FALCONET_LOG)",
            "transport": "of store, world and agents: peer (direct links, the router for discovery) or client "
            "(every message through the router); default $FALCONET_TRANSPORT, else peer for --policy replica and "
            "client for --policy central; client with --secure "
            '(docs/distributed.md, "Transport")',
        },
    )
    g = p.add_argument_group("distributed mode")
    g.add_argument(
        "--remote-agents",
        default="",
        metavar="ID,ID",
        help="agents not started here: they join with `falconet agent --connect ... --run NAME-s<s> --id ID`",
    )
    g.add_argument(
        "--hosts",
        type=int,
        default=1,
        metavar="K",
        help="spread the agent processes round-robin over K network namespaces, simulated hosts each behind "
        "a veth pair, with router, store and world on this side (needs root and `ip`; docs/hosts.md; default "
        "1: no namespaces)",
    )
    add_flag(g, "join_timeout", help="seconds the world waits for the store and every agent")
    add_flag(g, "action_timeout")
    add_flag(g, "max_restarts")
    add_flag(g, "restart_backoff")
    add_flag(g, "rejoin_timeout", default=DEFAULTS.supervised_rejoin_timeout)
    add_flag(
        g,
        "store_wait",
        help="seconds an agent waits for the store to come back before a failed predict goes again",
        default=DEFAULTS.supervised_store_wait,
    )
    add_policy_flag(
        g,
        "replica: every agent predicts on its own replica of its field, the store applies the learns and "
        "publishes node deltas; central: every predict is a round trip to the store",
    )
    add_flag(g, "max_lag")
    g.add_argument(
        "--secure",
        action="store_true",
        help="secured mode: fresh credentials per process and a router ACL with default deny, written "
        "to OUT/secure/ (docs/secure.md)",
    )
    g.add_argument(
        "--secure-dir",
        default=None,
        metavar="DIR",
        help="secured mode with the files `falconet secure-config` wrote into DIR (e.g. for a router "
        "and agents on other hosts); --run defaults to the run name they were made for",
    )


def _distributed_options(config: RunConfig, args: argparse.Namespace) -> DistributedOptions:
    """The DistributedOptions of `falconet run` (the run name of --resume, the secure setup)."""
    from launch.distributed import DistributedOptions, resume_run
    from launch.secure import load, setup_for_run

    secure = args.secure or args.secure_dir is not None
    if secure and args.zenoh_config:
        raise ValueError(
            "--secure and --secure-dir write each process's own Zenoh config; leave out "
            "--zenoh-config (add settings to the files of `falconet secure-config` instead)"
        )
    if args.secure and args.connect and not args.secure_dir:
        raise ValueError(
            "--secure makes credentials for a router of its own; to join a router elsewhere make the "
            "files with `falconet secure-config` and pass --secure-dir DIR"
        )
    if secure and args.transport == "peer":
        raise ValueError(
            "--transport peer with --secure: direct peer links bypass the router's access control, so a "
            "secured run uses client transport (docs/secure.md)"
        )
    run = args.run or (load(args.secure_dir).base_run if args.secure_dir else None)
    if args.resume is not None:
        run = resume_run(config, run)
    options = DistributedOptions(
        connect=args.connect,
        listen=args.listen,
        zenoh_config=args.zenoh_config,
        connect_timeout=args.connect_timeout,
        run=run,
        join_timeout=args.join_timeout,
        action_timeout=args.action_timeout,
        log_level=args.log_level,
        remote_agents=[a.strip() for a in args.remote_agents.split(",") if a.strip()],
        max_restarts=args.max_restarts,
        restart_backoff=args.restart_backoff,
        rejoin_timeout=args.rejoin_timeout,
        store_wait=args.store_wait,
        resume=args.resume is not None,
        policy=args.policy,
        max_lag=args.max_lag,
        hosts=args.hosts,
        **({"transport": args.transport} if args.transport else {}),
    )
    if secure:
        assert options.run is not None  # DistributedOptions names an unnamed run
        options.secure = setup_for_run(config, options.run, args.secure_dir)
    if config.workers > 1:
        print("falconet: note: distributed mode runs seeds one after another (--workers ignored)", file=sys.stderr)
    return options


def cmd_run(args: argparse.Namespace) -> int:
    from launch.api import run

    if args.resume is not None:
        if args.out is not None and Path(args.out) != Path(args.resume):
            raise ValueError(
                f"--resume {args.resume} continues the run in that directory; --out {args.out} "
                f"contradicts it (leave --out out)"
            )
        args.out = args.resume
    config = _config(args)
    from launch.live.session import live_for_run  # the live view (docs/live.md)

    live = live_for_run(args, config)
    if config.mode == "distributed":
        import logging

        from launch.distributed import RunFailed

        logging.basicConfig(level=logging.WARNING, format="falconet: %(levelname)s %(message)s")
        try:
            result = run(config, _distributed_options(config, args), live=live)
        except (RunFailed, ConnectionError) as exc:
            print(f"falconet: error: {exc}", file=sys.stderr)
            return Exit.FAILED
    else:
        if args.secure or args.secure_dir:
            raise ValueError("--secure and --secure-dir need --mode distributed")
        result = run(config, checkpoint_every=args.checkpoint_every, resume=args.resume is not None, live=live)
    print(
        f"final_success {result.final_success:.3f} | trials_to_80 {result.trials_to_80} | "
        f"nodes_total_final {result.nodes_total_final:.0f} | wall {result.summary['wall_s']:.1f}s | "
        f"results in {config.out}/"
    )
    return Exit.OK


def cmd_sweep(args: argparse.Namespace) -> int:
    from launch.tools.sweep import parse_axes, run_sweep

    if not args.vary:
        raise ValueError("sweep needs at least one --vary KEY=V1|V2")
    if args.mode != "inprocess":
        raise ValueError("sweep runs in-process only; use --mode inprocess")
    config = _config(args)
    run_sweep(config, parse_axes(args.vary), Path(args.out or f"results/sweep-{args.domain}"))
    return 0


def cmd_figures(args: argparse.Namespace) -> int:
    from launch.tools.figures import merged, parse_overrides, preset_overrides, run_figures, seed_range, select

    for name in ("trials", "workers"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name} must be a positive integer, got {getattr(args, name)}")
    seeds = seed_range(args.seeds, args.seed_list, args.holdout_seeds)
    only = [name.strip() for text in args.only for name in text.split(",") if name.strip()]
    names = select(only)  # an unknown name stops the command before any run
    preset_options, preset_params = preset_overrides(args.preset, names)
    options = merged(preset_options, parse_overrides(args.option, "--option", names))
    params = merged(preset_params, parse_overrides(args.param, "--param", names))
    reuse = Path(args.reuse) if args.reuse else None
    report = run_figures(args.trials, seeds, args.mode, Path(args.out), args.workers, reuse, only, options, params)
    print((Path(args.out) / "results.md").read_text())
    held = sum(1 for c in report["claims"] if c["holds"])
    print(f"{held}/{len(report['claims'])} claims hold | wall {report['wall_s']:.0f}s | figures in {args.out}/")
    return 0


def cmd_scale(args: argparse.Namespace) -> int:
    from launch.tools.scale import parse_sizes, run_scale, table

    for name in ("trials", "seeds", "workers"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name} must be a positive integer, got {getattr(args, name)}")
    only = [name.strip() for text in args.only for name in text.split(",") if name.strip()]
    out = Path(args.out)
    reuse = Path(args.reuse) if args.reuse else None
    report = run_scale(parse_sizes(args.sizes), args.trials, args.seeds, out, args.workers, only, reuse)
    (out / "scale.md").write_text(table(report))
    print(table(report))
    print(f"wall {report['wall_s']:.0f}s | scale.csv, scale.json, scale.md and figures in {out}/")
    return 0


def cmd_secure_config(args: argparse.Namespace) -> int:
    from launch.secure import generate, team_agents

    config = RunConfig(
        domain=args.domain,
        seeds=args.seeds,
        first_seed=args.first_seed,
        sensing=args.sensing,
        domain_options=_domain_options(args),
    )
    setup = generate(args.out, args.run, config.seed_list, team_agents(config))
    d = setup.directory
    print(
        f"secure files for run(s) {', '.join(setup.runs)} and agents {', '.join(setup.agents)} in {d}/ "
        f"(mode 0600; users.txt and router.json5 stay on the router host)\n"
        f"  router:   falconet router --listen tcp/0.0.0.0:7447 --zenoh-config {d}/router.json5\n"
        f"  launcher: falconet run {args.domain} --connect tcp/ROUTER:7447 --secure-dir {d} "
        f"[--remote-agents ID,ID] ...\n"
        f"  agent ID: copy {d}/agent-ID.json5 to its host, then falconet agent --connect tcp/ROUTER:7447 "
        f"--run {setup.runs[0]} --id ID --zenoh-config agent-ID.json5"
    )
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from launch.tools.replay import load, render

    if args.every < 1:
        raise ValueError(f"--every must be >= 1, got {args.every}")
    record = load(Path(args.recording))
    out = render(record, Path(args.out or Path(args.recording).with_suffix(".gif")), every=args.every)
    print(
        f"{len(record['frames'])} frames of {record['domain']} seed {record['seed']} trial {record['trial']} "
        f"({record['outcome']}) -> {out}"
    )
    return 0


def cmd_build_kernels(args: argparse.Namespace) -> int:
    from policy_store import aot

    path, reason = aot.ensure_built(force=True)
    if path is None:
        print(f"falconet: {reason}; agents fall back to numba JIT", file=sys.stderr)
        return 1
    print(f"ahead-of-time kernels: {path}")
    return 0


def cmd_baselines(args: argparse.Namespace) -> int:
    from launch.tools.baselines import run_baselines

    options = _domain_options(args) if args.domain in ("herding", "traffic") else {}
    json_path, replay = (Path(f) if f else None for f in (args.json, args.replay))
    run_baselines(args.domain, args.trials, args.first_seed, options, json_path, replay)
    return 0


def cmd_bench(args: argparse.Namespace, rest: list[str]) -> int:
    if args.what == "engine":
        from launch.tools.bench_engine import engine_main

        return engine_main(rest)
    if args.what == "bus":
        from launch.tools.bench_bus import bus_main

        return bus_main(rest)
    if args.what == "step":
        from launch.tools.bench_step import step_main

        return step_main(rest)
    if args.what == "modes":
        from launch.tools.bench_modes import modes_main

        return modes_main(rest)
    if args.what == "scale":
        from launch.tools.bench_scale import scale_main

        return scale_main(rest)
    raise ValueError(f"unknown benchmark {args.what!r}")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="falconet", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser(
        "run",
        help="train a team on a domain and write the results contract",
        description="Train TD-FALCON agents on a domain; writes trials.csv, summary.json, "
        "success.png and nodes.png into --out.",
    )
    _add_run_options(run)
    add_flag(
        run,
        "checkpoint_every",
        help="in-process: checkpoint each seed into OUT/checkpoint/ every N trials, after its last trial and on "
        "Ctrl-C/SIGTERM",
    )
    run.add_argument(
        "--resume",
        default=None,
        metavar="DIR",
        help="continue the interrupted run in DIR (its --out): in-process from its checkpoints, "
        "distributed from its rows files and store snapshots; give the run's own command, "
        "--trials may grow",
    )
    _add_distributed_options(run)
    from launch.live.session import add_live_argument  # the live view (docs/live.md)

    add_live_argument(run)
    sweep = sub.add_parser(
        "sweep",
        help="run a grid of parameter settings, one CSV of summaries",
        description="Every --vary KEY=V1|V2|... adds an axis; the grid is their product. "
        "Writes sweep.csv and sweep.json into --out.",
    )
    _add_run_options(sweep, default_mode="inprocess")
    sweep.add_argument(
        "--vary",
        action="append",
        default=[],
        metavar="KEY=V1|V2",
        help="a FieldParams axis, e.g. --vary 'rho=0.2,0.2,0.8|0.2,0.2,0.9' (repeatable)",
    )
    figures = sub.add_parser(
        "figures",
        help="the paper's four experiments: PNGs, CSVs and a results table",
        description="Traffic shared vs individual (Figures 2, 3) and herding CAT vs NAM vs "
        "joint action (Figures 5, 6), or the experiments --only names; writes PNGs, CSVs, results.md and "
        "figures.json into --out, and each run's results under --out/runs/. Every claim is judged by its "
        "95% bootstrap interval over the seeds (docs/results.md).",
    )
    figures.add_argument("--trials", type=int, default=3000, help="trials per seed (default 3000)")
    figures.add_argument(
        "--seeds", type=int, default=None, help="seeds per experiment, seeds 0..N-1 (default: 10, seeds 0-9)"
    )
    figures.add_argument(
        "--seed-list", default=None, metavar="FIRST-LAST", help="the seeds as an inclusive range, e.g. 5-14"
    )
    figures.add_argument(
        "--holdout-seeds",
        action="store_true",
        help="the seeds not used for tuning (5-14, docs/tuning.md), on which the claims are judged",
    )
    figures.add_argument(
        "--only",
        action="append",
        default=[],
        metavar="NAME[,NAME]",
        help="run only these experiments: traffic, herding or an experiment's name, e.g. herding-nam (repeatable)",
    )
    figures.add_argument(
        "--mode",
        choices=MODES,
        default="inprocess",
        help="inprocess (default) or distributed (every agent its own process)",
    )
    figures.add_argument(
        "--option",
        action="append",
        default=[],
        metavar="[NAME:]KEY=VALUE",
        help="a world option of the experiments whose world has KEY, or only of NAME (an experiment or a "
        "domain), e.g. --option herding:sheep_model=encircle (repeatable)",
    )
    figures.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="[NAME:]KEY=VALUE",
        help="a FieldParams value for every experiment, or only for NAME, e.g. --param herding-cat:eta=0.1 "
        "(repeatable)",
    )
    _add_preset(figures)
    figures.add_argument("--workers", type=int, default=2, help="inprocess: parallel processes (default 2)")
    figures.add_argument("--out", default="results/figures", help="output directory (default results/figures)")
    figures.add_argument(
        "--reuse",
        default=None,
        metavar="DIR",
        help="the --out of an earlier figures run: runs there with exactly this configuration "
        "are copied, not run again",
    )
    from launch.tools.scale import DEFAULT_SEEDS, DEFAULT_SIZES, DEFAULT_TRIALS

    scale = sub.add_parser(
        "scale",
        help="herding and traffic at growing team sizes: success, nodes and trials to 80% against team size",
        description="In-process runs of herding (NAM vs CAT, shared vs individual fields) and traffic (shared vs "
        "individual) at each team size, the world grown with the team; writes scale.csv, scale.json, scale.md "
        'and scale_*.png into --out, each run\'s results under --out/runs/ (docs/results.md, "Scaling the team").',
    )
    scale.add_argument(
        "--sizes",
        default=",".join(map(str, DEFAULT_SIZES)),
        metavar="N,N",
        help=f"team sizes (default {','.join(map(str, DEFAULT_SIZES))})",
    )
    scale.add_argument("--seeds", type=int, default=DEFAULT_SEEDS, help=f"seeds 0..N-1 (default {DEFAULT_SEEDS})")
    scale.add_argument("--trials", type=int, default=DEFAULT_TRIALS, help=f"trials per seed (default {DEFAULT_TRIALS})")
    scale.add_argument(
        "--only",
        action="append",
        default=[],
        metavar="NAME[,NAME]",
        help="run only these settings: herding, traffic or a setting's name, e.g. herding-nam-shared (repeatable)",
    )
    scale.add_argument("--workers", type=int, default=2, help="parallel processes (default 2)")
    scale.add_argument("--out", default="results/scale", help="output directory (default results/scale)")
    scale.add_argument(
        "--reuse",
        default=None,
        metavar="DIR",
        help="the --out of an earlier scale run (may be this --out): runs there with exactly this configuration "
        "are read back, not run again",
    )
    sc = sub.add_parser(
        "secure-config",
        help="credentials and router ACL for a secured run on several hosts",
        description="Write fresh per-process credentials, the router's ACL (default deny) and one "
        "Zenoh config per process into --out (docs/secure.md).",
    )
    sc.add_argument("domain", help="minefield, herding, traffic or echo (its agents get identities)")
    sc.add_argument("--run", required=True, metavar="NAME", help="base run name (seed s runs as NAME-s<s>)")
    sc.add_argument("--seeds", type=int, default=1, help="number of seeds (default 1)")
    sc.add_argument("--first-seed", type=int, default=0, help="first seed (default 0)")
    _add_sensing(sc)
    sc.add_argument("--vehicles", type=int, default=None, help="traffic: team size (default 4)")
    sc.add_argument("--option", action="append", default=[], metavar="KEY=VALUE", help="domain option (repeatable)")
    sc.add_argument("--out", required=True, metavar="DIR", help="directory for the files (made 0700)")
    replay = sub.add_parser(
        "replay",
        help="turn a recorded trial into an animated GIF or a PNG strip",
        description="Render a recording written by `falconet run --record N` (OUT/replays/seedS_trialT.json).",
    )
    replay.add_argument("recording", help="a replay JSON file")
    replay.add_argument(
        "--out", default=None, help="FILE.gif (animation) or FILE.png (strip); default: the recording's name with .gif"
    )
    replay.add_argument("--every", type=int, default=1, help="keep every K-th frame (default 1)")
    bl = sub.add_parser(
        "baselines",
        help="measure a world's trivial and hand-written policies (herding, traffic)",
        description="Play every baseline policy of the world for --trials trials; print a table and, with --json, "
        "write it (docs/worlds.md).",
    )
    bl.add_argument("domain", help="herding or traffic")
    bl.add_argument("--trials", type=int, default=1000, help="trials per policy (default 1000)")
    bl.add_argument(
        "--first-seed", type=int, default=None, help="first world seed (default 10000 for herding, 0 for traffic)"
    )
    bl.add_argument("--option", action="append", default=[], metavar="KEY=VALUE", help="domain option (repeatable)")
    bl.add_argument("--vehicles", type=int, default=None, help="traffic: team size (default 4)")
    bl.add_argument("--json", default=None, metavar="FILE", help="also write the measurements as JSON")
    bl.add_argument(
        "--replay", default=None, metavar="FILE", help="herding: also draw the team policy's first trial (GIF or PNG)"
    )
    sub.add_parser(
        "build-kernels",
        help="build the ahead-of-time kernels that agent processes load (once per machine and version)",
        description="Compile the kernels of policy_store/aot.py's MODULES into one extension module in the cache "
        "directory ($FALCONET_KERNEL_DIR, default ~/.cache/falconet/kernels) unless it is there; retries a failed "
        'build (docs/kernels.md, "Ahead-of-time kernels").',
    )
    b = sub.add_parser("bench", help="benchmarks that print numbers (engine, bus, step, modes, scale)", add_help=False)
    b.add_argument(
        "what",
        choices=["engine", "bus", "step", "modes", "scale"],
        help="which benchmark; `falconet bench engine --help`",
    )
    for name, what in SERVICES.items():
        sub.add_parser(name, help=f"{what[1]}; `falconet {name} --help`", add_help=False)
    sub.add_parser(
        "watch", help="a live view of a distributed run already going; `falconet watch --help`", add_help=False
    )
    return parser


def _service_main(command: str) -> Callable[[list[str], str], int]:
    """The main of a service command (its module's `main(argv, prog)`)."""
    module = importlib.import_module(SERVICES[command][0])
    return module.main


# command -> (module with main(argv, prog), what it is)
SERVICES = {
    "world": ("world_server.server", "the world server of one seed's run"),
    "store": ("policy_store.service", "the policy store of one seed's run"),
    "agent": ("agent_node.node", "one agent process that joins a run"),
    "router": ("launch.router", "a Zenoh router for falconet processes"),
}

COMMANDS = {
    "run": cmd_run,
    "sweep": cmd_sweep,
    "figures": cmd_figures,
    "scale": cmd_scale,
    "secure-config": cmd_secure_config,
    "replay": cmd_replay,
    "baselines": cmd_baselines,
    "build-kernels": cmd_build_kernels,
}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser()
    args, rest = parser.parse_known_args(argv)
    try:
        if args.command == "bench":
            return cmd_bench(args, rest)
        if args.command in SERVICES:
            return _service_main(args.command)(rest, f"falconet {args.command}")
        if args.command == "watch":
            from launch.live.session import watch_main

            return watch_main(rest)
        if rest:
            parser.error(f"unrecognized arguments: {' '.join(rest)}")
        return COMMANDS[args.command](args)
    except ValueError as exc:
        print(f"falconet: error: {exc}", file=sys.stderr)
        return Exit.USAGE
    except KeyboardInterrupt:
        print("falconet: interrupted", file=sys.stderr)
        return Exit.INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
