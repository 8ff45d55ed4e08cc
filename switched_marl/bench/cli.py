"""``switched-marl bench | leaderboard | compare | export | plot | prune | store``: the
benchmark commands (``store`` and ``prune``: :mod:`switched_marl.bench.store_cli`).

Wired into the main CLI through :func:`add_bench_parsers` and :func:`run_bench_command`;
also runnable alone as ``python -m switched_marl.bench.cli COMMAND ...``. A store, suite or
leaderboard error is one line on stderr and exit code 1; ``--debug`` shows the traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from switched_marl.bench.cli_parsers import (  # noqa: F401  (re-exported)
    BACKENDS,
    DEFAULT_STORE,
    _lockstep_arg,
    add_bench_parsers,
)

__all__ = ["DEFAULT_STORE", "add_bench_parsers", "main", "run_bench_command"]

COMMANDS = ("bench", "leaderboard", "compare", "export", "prune", "store", "plot", "report")


def _load_callable(target: str) -> Any:
    module_name, _, attr = target.partition(":")
    if not attr:
        raise SystemExit(f"--executor must be MODULE:FUNCTION, got {target!r}")
    try:
        return getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as exc:
        raise SystemExit(f"--executor {target!r}: {exc}") from exc


def _backend_and_executor(args: argparse.Namespace) -> tuple[str, Any]:
    """``--backend`` and ``--executor`` -> (backend, run callable or None: the built-in one)."""
    backend, target = args.backend or "local", args.executor
    if target in BACKENDS:
        raise SystemExit(
            f"--executor {target}: {target!r} is a backend (where runs execute): use "
            f"--backend {target}; --executor is the MODULE:FUNCTION that does one run"
        )
    if backend == "local":
        given = [
            flag
            for flag, value, default in (
                ("--address", args.address, None),
                ("--ray-num-cpus", args.ray_num_cpus, None),
                ("--ray-cpus-per-run", args.ray_cpus_per_run, 1.0),
                ("--ray-gpus-per-run", args.ray_gpus_per_run, 0.0),
                ("--ray-resources", args.ray_resources, None),
                ("--ray-max-retries", args.ray_max_retries, 2),
            )
            if value != default
        ]
        if given:
            raise SystemExit(f"{', '.join(given)}: only with --backend ray")
    return backend, (_load_callable(target) if target else None)


def _ray_options(args: argparse.Namespace) -> Any:
    import json

    from switched_marl.bench.ray_backend import RayOptions

    resources: dict[str, float] = {}
    if args.ray_resources:
        try:
            resources = json.loads(args.ray_resources)
        except json.JSONDecodeError as exc:
            raise SystemExit(f"--ray-resources is not JSON: {exc}") from exc
        if not isinstance(resources, dict) or not all(
            isinstance(v, (int, float)) for v in resources.values()
        ):
            raise SystemExit(f"--ray-resources must be an object of numbers, got {resources!r}")
    try:
        return RayOptions(
            address=args.address,
            num_cpus=args.ray_num_cpus,
            cpus_per_run=args.ray_cpus_per_run,
            gpus_per_run=args.ray_gpus_per_run,
            resources=resources,
            max_retries=args.ray_max_retries,
            max_in_flight=args.workers,
            fresh_process_per_run=not args.reuse_workers,
        )
    except ValueError as exc:
        raise SystemExit(f"error: {exc}") from exc


def _open_store(path: Path, must_exist: bool) -> Any:
    """The store at ``path``: an existing one read-only (``must_exist``: the reading
    commands, which never switch a foreign file to WAL mode), else opened for writing."""
    from switched_marl.bench.store import ResultsStore, StoreError

    if must_exist and not path.is_file():
        raise StoreError(f"{path}: no results store there (run `switched-marl bench` first)")
    return ResultsStore(path, readonly=must_exist)


def _allow_plugins(targets: list[str]) -> bool:
    """``--plugin``: allow these ``module:Class`` algorithms; False after a one-line error."""
    from switched_marl.algorithms.registry import allow_plugins

    try:
        allow_plugins(targets)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return False
    return True


def _print_todo(name: str, specs: list[Any], done: set[Any], store: Path, listed: bool) -> None:
    todo = [s for s in specs if s.key not in done]
    print(
        f"suite {name}: {len(specs)} runs, {len(specs) - len(todo)} already in "
        f"{store}, {len(todo)} to do"
    )
    if listed:
        for s in todo:
            print(f"  {s.label} ({s.episodes} episodes, eval every {s.eval_every})")


def _emit(text: str, output: Path | None) -> None:
    if output is None:
        sys.stdout.write(text)
    else:
        output.parent.mkdir(parents=True, exist_ok=True)
        output.write_text(text, encoding="utf-8")
        print(f"wrote {output}")


def _plots_dir(store: Path, suite: str | None, given: Path | None) -> Path:
    return given if given is not None else store.parent / "plots" / (suite or "all")


def _report_dir(store: Path, suite: str | None, given: Path | None) -> Path:
    return given if given is not None else store.parent / "report" / (suite or "all")


def _run_bench(args: argparse.Namespace) -> int:
    from switched_marl.bench.leaderboard import build_leaderboard
    from switched_marl.bench.render import render
    from switched_marl.bench.suite import SuiteError, load_suite

    if not _allow_plugins(args.plugins):
        return 2
    backend, executor = _backend_and_executor(args)
    options = None
    if backend == "ray":
        from switched_marl.bench.ray_backend import RayUnavailableError, require_ray

        try:
            require_ray()
        except RayUnavailableError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        options = _ray_options(args)
    try:
        suite = load_suite(args.suite, algorithms=(lambda name: None) if executor else None)
        specs = suite.select(args.envs, args.algos, args.seeds)
    except (SuiteError, ImportError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if not _tuning_finished_or_allowed(args, suite, specs):
        return 2
    timeout_s = args.timeout if args.timeout is not None else suite.timeout_s
    if args.dry_run:  # reads the store if there is one; creates and writes nothing
        done = set()
        if Path(args.store).is_file():
            with _open_store(args.store, must_exist=True) as store:
                done = store.finished_keys(include_failed=not args.retry_failed)
        _print_todo(suite.name, specs, done, args.store, listed=True)
        return 0
    with _open_store(args.store, must_exist=False) as store:
        done = store.finished_keys(include_failed=not args.retry_failed)
        _print_todo(suite.name, specs, done, args.store, listed=False)
        try:
            report = _execute_specs(args, specs, store, executor, options, timeout_s)
        except (ValueError, ConnectionError) as exc:
            if options is None:
                raise
            print(f"error: {exc}", file=sys.stderr)  # Ray: bad resources, no cluster there
            return 2
        _print_report(report)
        if report.interrupted:
            print("interrupted: rerun the same command to finish the suite", file=sys.stderr)
            return 130
        print(render(build_leaderboard(store, suite), "table"), end="")
        _plots_and_report(args, store, suite)
    return 0


def _tuning_finished_or_allowed(args: argparse.Namespace, suite: Any, specs: list[Any]) -> bool:
    """Whether the suite may run: its tuning studies are finished, or the user allowed
    unfinished ones (``--allow-unfinished-tuning``); otherwise the reasons are printed."""
    from switched_marl.bench.protocol import tuning_problems

    problems = tuning_problems(
        suite,
        sorted({s.env_id for s in specs}),
        list(suite.algorithms),
        running=sorted({s.algo for s in specs}),
    )
    if problems and not args.allow_unfinished_tuning:
        for line in problems:
            print(f"error: {line}", file=sys.stderr)
        print(
            f"error: suite {suite.name} is not a fair tuned-track comparison yet: finish the "
            "studies (switched-marl tune, docs/protocol.md) or pass --allow-unfinished-tuning",
            file=sys.stderr,
        )
        return False
    return True


def _execute_specs(
    args: argparse.Namespace,
    specs: list[Any],
    store: Any,
    executor: Any,
    options: Any,
    timeout_s: float | None,
) -> Any:
    """Run the pending specs on Ray (``options`` given) or the local process pool; the
    runner's report. Ray raises ValueError / ConnectionError for bad resources or no
    cluster."""
    if options is not None:
        from switched_marl.bench.ray_backend import run_specs_ray

        return run_specs_ray(
            specs,
            store,
            executor=executor,
            options=options,
            retry_failed=args.retry_failed,
            progress=not args.no_progress,
            timeout_s=timeout_s,
        )
    from switched_marl.bench.runner import run_specs

    return run_specs(
        specs,
        store,
        executor=executor,
        workers=args.workers,
        retry_failed=args.retry_failed,
        fresh_process_per_run=not args.reuse_workers,
        progress=not args.no_progress,
        lockstep=args.lockstep,
        timeout_s=timeout_s,
    )


def _print_report(report: Any) -> None:
    """The failures and the counts of what a bench invocation did."""
    for label, why in report.failures:
        print(f"failed: {label}: {why}", file=sys.stderr)
    print(
        f"done: {report.ok} ok, {report.failed} failed, {report.skipped} skipped, "
        f"{report.wall_time_s:.1f} s"
    )
    if report.claimed_elsewhere:
        print(
            f"{report.claimed_elsewhere} runs left to another bench process on this store "
            "(rerun when it is done to get the leaderboard of the whole suite)"
        )


def _plots_and_report(args: argparse.Namespace, store: Any, suite: Any) -> None:
    """After a suite: its plots and its HTML report (the loaded suite: a path works too)."""
    if args.no_plots:
        return
    from switched_marl.bench.plots import plot_all
    from switched_marl.bench.report import write_report

    out = _plots_dir(args.store, suite.name, args.plots)
    files = plot_all(store, out, suite)
    print(f"plots: {len(files)} files in {out}")
    if not args.no_report:
        index = write_report(store, suite, _report_dir(args.store, suite.name, args.report))
        print(f"report: {index}")


def run_bench_command(args: argparse.Namespace) -> int:
    """Run the parsed ``bench``/``leaderboard``/``export``/``prune``/``plot``/``store``
    command. A store, suite or empty-leaderboard error is one line on stderr and exit code
    1 (``--debug``: the traceback)."""
    import sqlite3

    from switched_marl.bench.leaderboard import LeaderboardError
    from switched_marl.bench.store import StoreError
    from switched_marl.bench.suite import SuiteError
    from switched_marl.catalogue import EnvIdError

    errors = (StoreError, SuiteError, LeaderboardError, EnvIdError, sqlite3.Error, OSError)
    try:
        return _run_command(args)
    except errors as exc:
        if getattr(args, "debug", False):
            raise
        message = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        if isinstance(exc, sqlite3.Error):
            message = f"{getattr(args, 'store', '?')}: {message}"
        elif isinstance(exc, EnvIdError):  # a stored run's env id (a store made elsewhere)
            message = f"{getattr(args, 'store', '?')}: a stored run's env: {message}"
        elif isinstance(exc, OSError):  # a full disk, a read-only folder: the file and why
            message = f"{exc.filename or getattr(args, 'store', '?')}: {exc.strerror or exc}"
        print(f"error: {message}", file=sys.stderr)
        return 1


def _run_compare(args: argparse.Namespace) -> int:
    from switched_marl.bench.compare import Board, parse_board, render_comparison
    from switched_marl.bench.leaderboard import build_leaderboard, resolve_suite

    boards = []
    for text in args.boards:
        try:
            name, path = parse_board(text)
        except ValueError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        args.store = path  # named by an error of this board's store
        suite = resolve_suite(name)
        with _open_store(path, must_exist=True) as store:
            board = build_leaderboard(store, suite)
        label = suite.name if suite is not None else name
        if any(b.name == label for b in boards):  # the same suite from another store
            label = f"{label}@{path}"
        boards.append(Board(name=label, store=path, leaderboard=board))
    _emit(render_comparison(boards, args.format), args.output)
    return 0


def _run_command(args: argparse.Namespace) -> int:
    from switched_marl.bench.suite import SuiteError

    if args.command == "bench":
        return _run_bench(args)
    if args.command == "compare":
        return _run_compare(args)
    if args.command in ("store", "prune"):
        from switched_marl.bench.store_cli import run_store_command

        if args.command == "prune":  # the same as `store prune`
            args.store_command = "prune"
        return run_store_command(args)
    if args.command in ("leaderboard", "plot", "export", "report") and args.suite is not None:
        from switched_marl.bench.leaderboard import resolve_suite

        try:
            args.suite = resolve_suite(args.suite)  # a name or a path; SuiteError if neither
        except SuiteError as exc:
            if Path(args.store).is_file():
                with _open_store(args.store, must_exist=True) as store:
                    if str(args.suite) in store.suites():
                        raise SuiteError(
                            f"{exc}; the store has runs of a suite {args.suite!r}: pass the "
                            "path of its suite file, so the leaderboard knows its current runs"
                        ) from exc
            raise
    with _open_store(args.store, must_exist=True) as store:
        if args.command == "leaderboard":
            from switched_marl.bench.leaderboard import build_leaderboard
            from switched_marl.bench.render import render

            _emit(render(build_leaderboard(store, args.suite), args.format), args.output)
        elif args.command == "export":
            from switched_marl.bench.export import export_csv, export_json

            fn = export_csv if args.format == "csv" else export_json
            name = None if args.suite is None else args.suite.name
            _emit(fn(store, name if args.format == "csv" else args.suite), args.output)
        elif args.command == "plot":
            from switched_marl.bench.plots import plot_all

            name = None if args.suite is None else args.suite.name
            out = _plots_dir(args.store, name, args.out)
            files = plot_all(store, out, args.suite)
            print(f"plots: {len(files)} files in {out}")
        elif args.command == "report":
            from switched_marl.bench.report import write_report

            name = None if args.suite is None else args.suite.name
            index = write_report(store, args.suite, _report_dir(args.store, name, args.out))
            print(f"report: {index}")
        else:
            raise SystemExit(f"not a bench command: {args.command!r}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m switched_marl.bench.cli``: the five commands without the main CLI."""
    parser = argparse.ArgumentParser(prog="switched-marl")
    parser.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    add_bench_parsers(sub)
    return run_bench_command(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
