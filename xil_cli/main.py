"""``xil demos | train | export | serve | eval | replay | record | info | sweep | sweep-table |
libero-table | realtime-study | steps-study``."""

from __future__ import annotations

import argparse
import json
import logging
import shlex
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from xil_cli.libero_table import add_flags as add_libero_table_flags
from xil_cli.realtime import add_realtime_flags, add_study_flags, realtime_options
from xil_cli.steps_study import add_flags as add_steps_flags


def _demos(args: argparse.Namespace) -> int:
    if args.suite:
        return _demos_suite(args)
    if args.episodes is None:
        raise ValueError("xil demos: --episodes is required (or --suite with --episodes-per-task)")
    from xil_cli.demos import run

    return run(args, _command_line(args))


def _train(args: argparse.Namespace) -> int:
    from training.config import load_train_config, match_note
    from training.distributed import Distributed, check_distributed, launch, under_torchrun
    from training.trainer import Trainer, latest_checkpoint
    from xil_server.checkpoint import read_json

    raw = read_json(args.config)
    overrides = list(args.set)
    if args.data:
        overrides.append(f"data={args.data}")
    cfg = load_train_config(raw, overrides)
    dist = Distributed.from_env()
    if args.nproc is not None and not under_torchrun():
        check_distributed(cfg.batch_size, cfg.policy.model_dump(), args.nproc)
        if args.nproc > 1:  # the same command in N processes (torchrun); they see WORLD_SIZE
            return launch(args.nproc, "xil_cli", args.argv)
    elif args.nproc is not None and args.nproc != dist.world:
        raise ValueError(f"--nproc {args.nproc}, but torchrun started {dist.world} processes")
    try:
        trainer = Trainer(cfg, args.out, command=_command_line(args), device=args.device, dist=dist)
        say = print if dist.is_main else (lambda *_: None)
        if args.resume:
            resume = Path(args.resume)
            if resume == Path(args.out) or (resume / "checkpoints").is_dir():
                found = latest_checkpoint(resume)
                if found is None:
                    raise SystemExit(f"xil train: {resume} has no checkpoints to resume from")
                resume = found
            trainer.resume(resume)
            say(f"xil train: resumed from {resume} at step {trainer.step}")
        processes = f" in {dist.world} processes" if dist.world > 1 else ""
        say(
            f"xil train: {cfg.name}: {trainer.policy.num_parameters():,} parameters"
            f"{match_note(trainer.cfg)}, "
            f"{len(trainer.data)} samples from {trainer.data.n_demos} demos{processes}"
        )
        model = trainer.fit(progress=not args.quiet)
        say(f"xil train: final EMA model -> {model}")
        # Every rank done with its collectives before any tears its group down: a gloo rank
        # whose peer closed the connections first can abort at exit ("terminate called").
        dist.barrier()
    finally:
        dist.stop()
    return 0


# `xil serve` flag -> ServerConfig field (dotted); each flag overrides the --config file.
SERVE_FLAGS = {
    "host": "host",
    "port": "port",
    "model": "model",
    "models": "models",
    "name": "model_name",
    "default_model": "default_model",
    "device": "device",
    "threads": "threads",
    "runtime": "runtime",
    "export_cache": "export_cache",
    "compile": "compile",
    "max_batch_size": "batching.max_batch_size",
    "max_wait_ms": "batching.max_wait_ms",
    "batching": "batching.mode",
    "max_sessions": "sessions.max_sessions",
    "idle_timeout_s": "sessions.idle_timeout_s",
    "max_message_bytes": "max_message_bytes",
    "metrics_port": "metrics_port",
    "token_file": "auth_token_file",
    "tls_cert": "tls.cert",
    "tls_key": "tls.key",
    "tls_client_ca": "tls.client_ca",
    "drain_s": "drain_s",
    "openpi_port": "openpi.port",
    "openpi_origin": "openpi.origins",
    "reflection": "reflection.enabled",
}


def _serve(args: argparse.Namespace) -> int:
    from xil_server.config import parse_overrides
    from xil_server.serving.config import load_server_config
    from xil_server.serving.run import serve

    overrides = {field: getattr(args, flag) for flag, field in SERVE_FLAGS.items()}
    overrides = {k: str(v) if isinstance(v, Path) else v for k, v in overrides.items()}
    overrides.update(parse_overrides(args.set))
    serve(load_server_config(args.config, overrides), ready_file=args.ready_file)
    return 0


def _token(args: argparse.Namespace) -> str | None:
    """``--token``, or the first line of ``--token-file`` (keeps it out of ``ps``)."""
    if args.token_file is not None:
        lines = Path(args.token_file).read_text().split()
        if not lines:
            raise ValueError(f"--token-file {args.token_file}: the file is empty, a token expected")
        return lines[0]
    return str(args.token) if args.token else None


def _connection(args: argparse.Namespace) -> dict[str, str | None]:
    """The ``add_connection_flags`` values as PolicyClient / EvalConfig keyword arguments."""

    def path(value: Path | None) -> str | None:
        return None if value is None else str(value)

    if (args.tls_cert is None) != (args.tls_key is None):
        raise ValueError(
            "--tls-cert and --tls-key go together (the client certificate and its key)"
        )
    if args.tls_cert is not None and args.tls_ca is None:
        raise ValueError("--tls-cert needs --tls-ca (the CA that signed the server's certificate)")
    return {
        "token": _token(args),
        "tls_ca": path(args.tls_ca),
        "tls_cert": path(args.tls_cert),
        "tls_key": path(args.tls_key),
    }


def _eval(args: argparse.Namespace) -> int:
    if args.suite:
        return _eval_suite(args)
    from clients.sim.evaluate import EvalConfig, evaluate, print_summary
    from clients.sim.tasks import task_spec

    cfg = EvalConfig(
        **_run_options(args),
        task=args.task,
        episodes=args.episodes,
        seed_start=args.seed_start,
        horizon=args.horizon or task_spec(args.task).horizon,
        instruction=args.instruction,
        pointcloud_cameras=[c.strip() for c in args.pointcloud_cameras.split(",") if c.strip()]
        or None,
        image_encoding=_image_encoding(args),
    )
    report = evaluate(cfg, progress=not args.quiet)
    _finish_report(args, report, print_summary)
    return 0


def _run_options(args: argparse.Namespace) -> dict[str, Any]:
    """The fields every evaluation shares (clients.sim.runner.RunOptions)."""
    return {
        **_connection(args),
        "server": args.server,
        "model": args.model_name,
        "denoising_steps": args.denoising_steps,
        "deadline_ms": args.deadline_ms,
        "execute": args.execute,
        "workers": args.workers,
        "ray": args.ray,
        "realtime": realtime_options(args),
        "record": str(args.record) if args.record else None,
    }


def _image_encoding(args: argparse.Namespace) -> str:
    """``--jpeg-quality Q`` / ``--png`` as an EvalConfig / SuiteConfig ``image_encoding``."""
    from xil.images import ImageEncoding

    if args.png:
        return "png"
    if args.jpeg_quality is None:
        return ""
    return ImageEncoding("jpeg", args.jpeg_quality).spec  # (refuses a quality beyond 1..100)


def _finish_report(
    args: argparse.Namespace, report: dict[str, Any], show: Callable[[dict[str, Any]], None]
) -> None:
    from xil.provenance import git_commit

    report["command"] = _command_line(args)
    report["git_commit"] = git_commit()
    show(report)
    if args.report:
        Path(args.report).parent.mkdir(parents=True, exist_ok=True)
        Path(args.report).write_text(json.dumps(report, indent=2) + "\n")
        print(f"report -> {args.report}")


# LIBERO runs on robosuite 1.4.0 in its own venv (`make libero`); `xil eval --suite` from
# another environment runs the same command there.
LIBERO_PYTHON = Path(__file__).resolve().parents[1] / ".venv-libero" / "bin" / "python"


def _in_libero_venv(args: argparse.Namespace) -> int | None:
    """Where ``libero`` cannot be imported, the same command's exit status, run by the LIBERO
    venv's python (``$XIL_LIBERO_PYTHON``, else .venv-libero); None: run it here."""
    import importlib.util
    import os
    import subprocess

    if importlib.util.find_spec("libero") is not None:
        return None
    python = Path(os.environ.get("XIL_LIBERO_PYTHON", LIBERO_PYTHON))
    if not python.exists():
        raise ValueError(
            f"LIBERO is not installed here and {python} does not exist: run `make libero`"
        )
    return subprocess.run([str(python), "-m", "xil_cli", *args.argv]).returncode


def _demos_suite(args: argparse.Namespace) -> int:
    if (status := _in_libero_venv(args)) is not None:
        return status
    from clients.libero.demos import IMAGE_SIZE, record_suite_demos
    from clients.sim.experts.perturb import Perturbation

    summary = record_suite_demos(
        args.suite,
        args.tasks,
        args.episodes_per_task,
        args.out,
        seed_start=args.seed_start,
        images=not args.state_only,
        image_size=args.image_size or IMAGE_SIZE,
        progress=not args.quiet,
        perturb=Perturbation.parse(args.perturb) if args.perturb else None,
    )
    print(
        f"xil demos: attempted {summary.attempted}, kept {summary.kept} successful episodes "
        f"({summary.total_steps} steps) in {summary.seconds:.1f} s -> {args.out}"
    )
    wanted = args.episodes_per_task * len(summary.per_task)
    return 0 if summary.kept == wanted else 1


def _eval_suite(args: argparse.Namespace) -> int:
    if (status := _in_libero_venv(args)) is not None:
        return status
    from clients.libero.evaluate import SuiteConfig, evaluate_suite, print_suite_summary

    cfg = SuiteConfig(
        **_run_options(args),
        suite=args.suite,
        tasks=args.tasks,
        init_states=args.init_states,
        horizon=args.horizon,
        image_encoding=_image_encoding(args),
        layout_shift=args.layout_shift,
    )
    report = evaluate_suite(cfg, progress=not args.quiet)
    _finish_report(args, report, print_suite_summary)
    return 0


def _replay(args: argparse.Namespace) -> int:
    from xil_cli.replay import run

    return run(args, _connection(args))


def _merge_demos(args: argparse.Namespace) -> int:
    from training.merge import merge_demos

    counts = merge_demos(args.inputs, args.out)
    print(f"xil merge-demos: {args.out}: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    return 0


def _record(args: argparse.Namespace) -> int:
    from xil_cli.record import record_evaluation

    record = record_evaluation(args.model, str(args.evaluation), args.name)
    print(
        f"xil record: {args.model}/config.json evaluation.{args.name} <- {args.evaluation} "
        f"({record['successes']}/{record['episodes']} successes)"
    )
    return 0


def _sweep(args: argparse.Namespace) -> int:
    from training.sweep import Axis, SweepConfig, run_sweep
    from xil_server.checkpoint import read_json

    overrides = list(args.set) + ([f"data={args.data}"] if args.data else [])
    cfg = SweepConfig(
        base=read_json(args.config),
        axes=[Axis.parse(a) for a in args.grid],
        out=args.out,
        overrides=overrides,
        episodes=args.episodes,
        seed_start=args.seed_start,
        denoising_steps=args.denoising_steps,
        workers=args.workers,
        horizon=args.horizon,
        command=_command_line(args),
    )
    run_sweep(cfg, progress=not args.quiet)
    print((args.out / "results.md").read_text())
    print(f"xil sweep: table -> {args.out / 'results.md'} and {args.out / 'results.json'}")
    return 0


def _sweep_table(args: argparse.Namespace) -> int:
    from training.tables import merge_results, planned_cells, write_table

    cells, commands = merge_results(args.results)
    planned = [cell for grid in args.planned for cell in planned_cells(grid)]
    write_table(args.out, cells, commands, planned)
    png = _sweep_plot(args.out, cells)
    print(args.out.with_suffix(".md").read_text())
    print(f"xil sweep-table: {len(cells)} cells -> {args.out}.md, {args.out}.json and {png}")
    return 0


def _libero_table(args: argparse.Namespace) -> int:
    from xil_cli.libero_table import run

    return run(args, _command_line(args))


def _sweep_plot(out: Path, cells: list[dict[str, Any]]) -> Path:
    """OUT.png: each row of the table (cells pooled over training seeds) with its pooled
    success rate and 95 % Wilson interval."""
    from training.stats import seed_groups
    from xil_cli.plots import interval_plot

    groups = seed_groups(cells)
    names = " / ".join(groups[0].axes) if groups else ""
    labels = [
        " / ".join(map(str, g.axes.values())) + f" ({len(g.seeds)} seed{'s' * (len(g.seeds) > 1)})"
        for g in groups
    ]
    rates = [100 * g.successes / g.episodes for g in groups]
    cis = [(100 * g.pooled_ci95[0], 100 * g.pooled_ci95[1]) for g in groups]
    title = f"{names}: pooled success (95 % Wilson)"
    return interval_plot(out.with_suffix(".png"), labels, rates, cis, "success rate (%)", title)


def _realtime_study(args: argparse.Namespace) -> int:
    from xil_cli.realtime_study import study_from_args

    return study_from_args(args, _command_line(args))


def _steps_study(args: argparse.Namespace) -> int:
    from xil_cli.steps_study import study_from_args

    return study_from_args(args, _command_line(args))


def _export(args: argparse.Namespace) -> int:
    from xil_server.export.onnx import export_model

    report = export_model(args.model, args.out, opset=args.opset, tolerance=args.tolerance)
    diffs = ", ".join(
        f"{k.replace('steps_', '')} steps {v:.2e}" for k, v in report.max_abs_diff.items()
    )
    print(
        f"xil export: {args.model} -> {report.out} (opset {report.opset}); parity max abs "
        f"action difference: {diffs} (tolerance {report.tolerance:g})"
    )
    return 0


def _info(args: argparse.Namespace) -> int:
    from google.protobuf.json_format import MessageToDict

    from clients.client import PolicyClient

    connection = _connection(args)
    with PolicyClient(
        args.server,
        model=args.model,
        token=connection["token"],
        tls_ca=Path(connection["tls_ca"]) if connection["tls_ca"] else None,
        tls_cert=Path(connection["tls_cert"]) if connection["tls_cert"] else None,
        tls_key=Path(connection["tls_key"]) if connection["tls_key"] else None,
    ) as client:
        print(json.dumps(MessageToDict(client.info), indent=2))
    return 0


def _command_line(args: argparse.Namespace) -> str:
    """How this command was run, for the records it writes (quoted as a shell would need)."""
    return shlex.join(["xil", *args.argv])


def add_set(p: argparse.ArgumentParser, help: str) -> None:
    """``--set KEY=VALUE`` (repeatable): a dotted config field, the value parsed as JSON."""
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=help)


def add_connection_flags(p: argparse.ArgumentParser) -> None:
    """How a client reaches a server started with ``--token-file`` / ``--tls-*``."""
    token = p.add_mutually_exclusive_group()
    token.add_argument("--token", help="bearer token (visible in ps: prefer --token-file)")
    token.add_argument("--token-file", type=Path, help="file whose first line is the token")
    p.add_argument("--tls-ca", type=Path, help="PEM CA of the server's certificate (enables TLS)")
    p.add_argument("--tls-cert", type=Path, help="PEM client certificate (mutual TLS)")
    p.add_argument("--tls-key", type=Path, help="PEM key of --tls-cert")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="xil", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("demos", help="record scripted demonstrations to HDF5")
    p.add_argument(
        "--task", default="Lift", help="a task (docs/tasks.md); --measure-only: a list or all"
    )
    p.add_argument("--episodes", type=int, help="robosuite: successful demos to keep")
    p.add_argument(
        "--suite",
        default="",
        help="a LIBERO suite with a scripted expert (libero_object, libero_spatial): demos in "
        "LIBERO's schema from seeded sampled init states, both cameras at 128 px unless "
        "--image-size (runs in .venv-libero; docs/libero.md)",
    )
    p.add_argument("--tasks", default="", help="--suite: task indices, e.g. 0-9 (default all)")
    p.add_argument("--episodes-per-task", type=int, default=50, help="--suite: demos per task")
    p.add_argument("--state-only", action="store_true", help="--suite: no camera images")
    p.add_argument("--out", type=Path, required=True, help="HDF5 file (--measure-only: OUT.md)")
    p.add_argument("--seed-start", type=int, default=0, help="demo seeds stay below 100000")
    p.add_argument("--max-steps", type=int, default=None, help="default: the task's horizon")
    p.add_argument(
        "--perturb",
        default="",
        help="DART-style: execute the expert's actions perturbed, record the clean ones, "
        "e.g. sigma=0.2,push_prob=0.02,push_steps=5,push_scale=0.5,seed=0",
    )
    p.add_argument(
        "--measure-only",
        action="store_true",
        help="run the experts without recording; write the success table OUT.md and OUT.json",
    )
    p.add_argument(
        "--resume", action="store_true", help="--measure-only: keep tasks measured already"
    )
    p.add_argument(
        "--cameras",
        default="",
        help="record <camera>_image for these cameras, e.g. agentview,robot0_eye_in_hand",
    )
    p.add_argument(
        "--image-size",
        type=int,
        default=None,
        help="camera images are SIZE x SIZE (default 84; --suite: 128, as LIBERO's datasets)",
    )
    p.add_argument("--depth", action="store_true", help="also <camera>_depth, in metres")
    p.add_argument(
        "--pointcloud", type=int, default=0, metavar="N", help="also a point cloud of N points"
    )
    p.add_argument(
        "--pointcloud-cameras",
        default="",
        help="depth cameras of the point cloud (default agentview,sideview)",
    )
    p.add_argument("--pointcloud-rgb", action="store_true", help="(N, 6): xyz + rgb in [0, 1]")
    p.add_argument("--pointcloud-sampling", choices=("random", "fps"), default="random")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_demos)

    p = sub.add_parser(
        "merge-demos", help="demo files recorded in parallel (other --tasks) -> one file"
    )
    p.add_argument("inputs", type=Path, nargs="+", help="HDF5 demo files, in the order to keep")
    p.add_argument("--out", type=Path, required=True, help="the merged HDF5 file")
    p.set_defaults(func=_merge_demos)

    p = sub.add_parser("train", help="train a policy from a config file")
    p.add_argument("--config", type=Path, required=True, help="JSON training config")
    p.add_argument("--out", type=Path, required=True, help="run directory")
    p.add_argument("--data", help="override the config's data file")
    add_set(p, "override a config field, e.g. --set steps=500 --set policy.dim=64")
    p.add_argument(
        "--resume", help="a checkpoint directory, or a run directory (latest checkpoint)"
    )
    p.add_argument("--device", default="cpu", help="cpu (default), cuda or cuda:N")
    p.add_argument(
        "--nproc",
        type=int,
        help="train in N processes with DDP (re-runs this command under torchrun; gloo on "
        "CPU, nccl and one GPU each with --device cuda); batch_size stays the global batch",
    )
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_train)

    p = sub.add_parser("serve", help="serve models over gRPC (flags override --config)")
    p.add_argument("--config", type=Path, default=None, help="server config file (JSON)")
    p.add_argument("--model", type=Path, help="one model directory (default: shipped model)")
    p.add_argument("--models", type=Path, help="model repository: one model per subdirectory")
    p.add_argument("--name", help="name of the --model for clients (default: its config name)")
    p.add_argument("--default-model", help="model of requests that name none")
    p.add_argument("--host", help="default 127.0.0.1")
    p.add_argument("--port", type=int, help="default 50051; 0 picks a free port")
    p.add_argument("--device", help="cpu (default), cuda or cuda:N (docs/gpu.md)")
    p.add_argument(
        "--compile",
        choices=("off", "default", "reduce-overhead", "max-autotune"),
        help="torch.compile the torch denoiser (reduce-overhead: CUDA graphs); default off",
    )
    p.add_argument("--threads", type=int, help="runtime intra-op threads per model (default 1)")
    p.add_argument(
        "--runtime",
        choices=("auto", "torch", "onnx"),
        help="auto (default): what the model directory holds; onnx: serve a torch checkpoint "
        "through an ONNX export made and parity-checked at load (needs --export-cache)",
    )
    p.add_argument(
        "--export-cache", type=Path, help="where --runtime onnx writes and reuses its exports"
    )
    p.add_argument("--max-batch-size", type=int, help="dynamic batching; 1 turns it off")
    p.add_argument("--max-wait-ms", type=float, help="how long a batch waits to fill (default 0)")
    p.add_argument(
        "--batching",
        choices=("request", "step"),
        help="step (default): requests join a running batch at its next denoising step; "
        "request: a batch is requests of one step count, run start to end",
    )
    p.add_argument("--max-sessions", type=int, help="concurrent StreamActions sessions")
    p.add_argument("--idle-timeout-s", type=float, help="close sessions silent this long")
    p.add_argument("--max-message-bytes", type=int, help="gRPC message limit, both directions")
    p.add_argument("--metrics-port", type=int, help="serve Prometheus /metrics on this port")
    p.add_argument("--token-file", type=Path, help="accepted bearer tokens, one per line")
    p.add_argument("--tls-cert", type=Path, help="PEM certificate (enables TLS)")
    p.add_argument("--tls-key", type=Path, help="PEM private key")
    p.add_argument("--tls-client-ca", type=Path, help="PEM CA: require client certs (mTLS)")
    p.add_argument("--drain-s", type=float, help="grace for in-flight work on SIGTERM")
    p.add_argument(
        "--openpi-port", type=int, help="also serve openpi's websocket protocol (0: a free port)"
    )
    p.add_argument(
        "--openpi-origin",
        action="append",
        help="a browser origin the websocket door accepts (repeat for more); by default only "
        "clients that send no Origin header (robots, openpi-client)",
    )
    p.add_argument(
        "--no-reflection",
        dest="reflection",
        action="store_const",
        const=False,
        help="do not serve gRPC server reflection (grpcurl then needs the .proto files)",
    )
    add_set(p, "any other config field, e.g. --set sessions.max_sessions=8")
    p.add_argument(
        "--ready-file", type=Path, default=None, help="write the bound port here once serving"
    )
    p.set_defaults(func=_serve)

    p = sub.add_parser("eval", help="evaluate a served policy in robosuite or on a LIBERO suite")
    p.add_argument(
        "--server",
        default="127.0.0.1:50051",
        help="HOST:PORT; replicas: HOST:PORT,HOST:PORT (balanced round-robin, a session "
        "fails over to another) or dns:///NAME:PORT (docs/scaling.md)",
    )
    p.add_argument("--task", default="Lift", help="robosuite task (without --suite)")
    p.add_argument(
        "--suite",
        default="",
        help="a LIBERO suite: libero_object, libero_spatial, libero_goal or libero_10 "
        "(runs in .venv-libero; docs/libero.md)",
    )
    p.add_argument("--tasks", default="", help="--suite: task indices, e.g. 0,3-5 (default all)")
    p.add_argument(
        "--init-states",
        default="",
        help="--suite: official init states per task, e.g. 0-9 (default all 50)",
    )
    p.add_argument(
        "--layout-shift",
        default="",
        metavar="KIND[:SEED]",
        help="--suite: move the objects of each init state: permute[:SEED] or jitter:R[:SEED] "
        "(R metres), checked for physical validity (docs/libero.md)",
    )
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed-start", type=int, default=100_000)
    steps = p.add_mutually_exclusive_group()
    steps.add_argument("--denoising-steps", type=int, default=None)
    steps.add_argument(
        "--deadline-ms",
        type=float,
        default=None,
        help="a latency budget per chunk instead of a step count: the server runs the most "
        "steps that fit it at its load (docs/wire.md)",
    )
    p.add_argument(
        "--execute", type=int, default=None, help="actions executed per chunk (default: all)"
    )
    p.add_argument(
        "--horizon",
        type=int,
        default=None,
        help="steps per episode (default: the task's, e.g. 200 for Lift, 400 for PickPlaceCan; "
        "--suite: the suite's, e.g. 280 for libero_object)",
    )
    p.add_argument("--model-name", default="", help="model to ask the server for")
    p.add_argument("--report", type=Path, default=None, help="write the JSON report here")
    p.add_argument(
        "--workers",
        type=int,
        default=1,
        help="episodes in parallel processes (default 1); with --ray and no address, the "
        "local Ray's CPUs",
    )
    p.add_argument(
        "--ray",
        nargs="?",
        const="local",
        default=None,
        metavar="ADDRESS",
        help="run the episodes as Ray tasks: alone, on a Ray started here (loopback only); "
        "with a cluster's ADDRESS (HOST:PORT, ray://HOST:PORT, auto), there (pip install -e "
        "'.[ray]'; docs/scaling.md)",
    )
    p.add_argument(
        "--instruction", default="", help="each episode's instruction (language-conditioned models)"
    )
    p.add_argument(
        "--pointcloud-cameras",
        default="",
        help="depth cameras of a model's point cloud (default agentview,sideview)",
    )
    p.add_argument(
        "--record",
        type=Path,
        default=None,
        metavar="DIR",
        help="write one msgpack recording per episode here (docs/recordings.md)",
    )
    frames = p.add_mutually_exclusive_group()
    frames.add_argument(
        "--jpeg-quality",
        type=int,
        default=None,
        metavar="Q",
        help="send camera frames as JPEG files of quality Q (1-100) instead of raw bytes "
        "(docs/wire.md, 'Encoded images')",
    )
    frames.add_argument(
        "--png", action="store_true", help="send camera frames as PNG files (lossless)"
    )
    add_connection_flags(p)
    add_realtime_flags(p)
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_eval)

    p = sub.add_parser(
        "replay", help="check, replay against a server, or render an `xil eval --record` file"
    )
    p.add_argument("file", type=Path, help="a recording (.xilrec)")
    p.add_argument(
        "--server",
        help="resend its frames to HOST:PORT and compare the chunks (replicas: "
        "HOST:PORT,HOST:PORT or dns:///NAME:PORT, docs/scaling.md)",
    )
    p.add_argument(
        "--model-name", default=None, help="--server: model to ask for (default: recorded)"
    )
    p.add_argument(
        "--atol", type=float, default=0.0, help="--server: allowed max abs difference (default 0)"
    )
    p.add_argument("--video", type=Path, help="write its camera frames to this video (e.g. .mp4)")
    p.add_argument("--fps", type=float, default=None, help="--video: default the control rate")
    p.add_argument("--info", action="store_true", help="print the header and what the frames hold")
    add_connection_flags(p)
    p.set_defaults(func=_replay)

    p = sub.add_parser("record", help="merge an `xil eval --report` file into a model's config")
    p.add_argument("--model", type=Path, required=True, help="model directory")
    p.add_argument("--evaluation", type=Path, required=True, help="the xil eval report (JSON)")
    p.add_argument("--name", required=True, help="record name, e.g. test or validation")
    p.set_defaults(func=_record)

    p = sub.add_parser("sweep", help="train and evaluate a grid over the axes; write a table")
    p.add_argument("--config", type=Path, required=True, help="base training config (JSON)")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument(
        "--grid",
        action="append",
        required=True,
        metavar="AXIS=V1,V2",
        help="e.g. --grid backbone=transformer,mamba,xlstm --grid head=bc,ddpm,beso,rf",
    )
    p.add_argument("--data", help="override the config's data file")
    add_set(p, "applied to every cell, e.g. --set steps=2000")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed-start", type=int, default=100_000)
    p.add_argument("--denoising-steps", type=int, default=None)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--horizon", type=int, default=None, help="default: the task's horizon")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_sweep)

    p = sub.add_parser("sweep-table", help="one table from several sweeps")
    p.add_argument(
        "results",
        type=Path,
        nargs="+",
        help="results.json files or sweep directories (their finished cells), in row order",
    )
    p.add_argument("--out", type=Path, required=True, help="writes OUT.md and OUT.json")
    p.add_argument(
        "--planned",
        action="append",
        default=[],
        metavar="AXIS=V1,V2;AXIS=...",
        help="a grid the study meant to run (repeatable): its cells without a result are listed",
    )
    p.set_defaults(func=_sweep_table)

    p = sub.add_parser("libero-table", help="the LIBERO results page from suite reports")
    add_libero_table_flags(p)
    p.set_defaults(func=_libero_table)

    p = sub.add_parser(
        "realtime-study", help="success and completion time against latency, every strategy"
    )
    add_study_flags(p)
    p.set_defaults(func=_realtime_study)

    p = sub.add_parser(
        "steps-study", help="success and latency against denoising steps, several models"
    )
    add_steps_flags(p)
    p.set_defaults(func=_steps_study)

    from xil_cli.import_xil import add_flags as add_import_xil_flags
    from xil_cli.import_xil import run as import_xil

    p = sub.add_parser("import-xil", help="import a run of the reference X-IL code")
    add_import_xil_flags(p)
    p.set_defaults(func=import_xil)

    p = sub.add_parser("export", help="export a checkpoint to ONNX (served without torch)")
    p.add_argument("--model", type=Path, required=True, help="checkpoint directory")
    p.add_argument("--out", type=Path, required=True, help="exported model directory")
    p.add_argument("--opset", type=int, default=17)
    p.add_argument("--tolerance", type=float, default=1e-4, help="max abs action difference")
    p.set_defaults(func=_export)

    p = sub.add_parser("info", help="print a server's GetPolicyInfo")
    p.add_argument(
        "--server",
        default="127.0.0.1:50051",
        help="HOST:PORT, several comma-separated, or dns:///NAME:PORT",
    )
    p.add_argument("--model", default="", help="which served model (default: the server's)")
    add_connection_flags(p)
    p.set_defaults(func=_info)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    try:
        return int(args.func(args))
    except KeyboardInterrupt:
        return 130
    except Exception as err:  # a clear one-line error, not a traceback, for known failures
        from xil_server.checkpoint import CheckpointError

        known: tuple[type[BaseException], ...] = (CheckpointError, FileNotFoundError, ValueError)
        if isinstance(err, known) and not args.verbose:
            print(f"xil {args.command}: error: {err}", file=sys.stderr)
            return 2
        raise
