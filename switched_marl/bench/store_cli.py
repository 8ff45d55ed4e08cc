"""``switched-marl store merge | rekey | prune | accounting``: store upkeep through the store
API (:class:`~switched_marl.bench.store.ResultsStore`; no SQL outside ``store.py``).

- ``merge SOURCE --suite S``: copy the ok runs of SOURCE whose key is a run of suite S's
  current file (a piece of a suite run into a store of its own) into ``--store``.
- ``rekey --suite S``: give each stored run of S the current key of its (env, algorithm,
  seed) where it provably had the same configuration (after a change of how keys are
  computed): its stored run config equals the current one, and the preset tables for its
  env and its env card at the run's own git commit parse to what they are now.
- ``prune --suite S``: delete runs of an older configuration that a current run replaces.
- ``accounting``: the measured wall time of every training process that stored runs
  (a lockstep group or a plain run), with the serial sum and the longest-first schedule
  on ``--workers`` workers.

Every command that changes the store is a dry run unless ``--write``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from collections import defaultdict
from pathlib import Path
from typing import Any

from switched_marl.bench.store import ResultsStore, RunRecord, StoreError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = [
    "accounting_markdown",
    "add_store_parser",
    "processes",
    "rekey_plan",
    "run_store_command",
]


def add_store_parser(subparsers: Any, store_arg: Any) -> None:
    """Add ``store`` with its subcommands; ``store_arg(parser)`` adds ``--store``."""
    st = subparsers.add_parser("store", help="merge, rekey, prune or account a results store")
    sub = st.add_subparsers(dest="store_command", metavar="ACTION", required=True)

    mg = sub.add_parser("merge", help="copy another store's ok runs of a suite into --store")
    mg.add_argument("source", type=Path, help="the store to copy from")
    mg.add_argument("--suite", required=True, help="only runs of this suite's current file")
    store_arg(mg)
    mg.add_argument("--replace", action="store_true", help="SOURCE runs replace stored ok ones")
    mg.add_argument(
        "--drop-superseded",
        action="store_true",
        help="then delete runs of an older configuration whose seed now has a current run",
    )
    mg.add_argument("--write", action="store_true", help="change the store (default: list)")

    rk = sub.add_parser("rekey", help="current keys for runs whose configuration is unchanged")
    rk.add_argument("--suite", required=True)
    store_arg(rk)
    rk.add_argument("--repo", type=Path, default=None, help="git checkout (default: this one)")
    rk.add_argument("--write", action="store_true", help="change the store (default: list)")

    pr = sub.add_parser(
        "prune", help="delete runs of an older configuration a current run replaces"
    )
    pr.add_argument("--suite", required=True)
    store_arg(pr)
    pr.add_argument("--write", action="store_true", help="delete (default: only list)")

    ac = sub.add_parser("accounting", help="measured wall time of each stored training process")
    ac.add_argument("--suite", default=None, help="only this suite's runs (default: all)")
    store_arg(ac)
    ac.add_argument("--workers", type=int, default=2, help="workers of the schedule (default 2)")
    ac.add_argument("--output", type=Path, default=None, help="write markdown to a file")


def run_store_command(args: argparse.Namespace) -> int:
    """Run the parsed ``store`` subcommand."""
    from switched_marl.bench.suite import load_suite

    if not Path(args.store).is_file():
        raise StoreError(f"{args.store}: no results store there")
    action = args.store_command
    if action == "accounting":
        with ResultsStore(args.store, readonly=True) as store:
            text = accounting_markdown(store, args.suite, args.workers)
        if args.output is None:
            sys.stdout.write(text)
        else:
            args.output.write_text(text, encoding="utf-8")
            print(f"wrote {args.output}")
        return 0
    suite = load_suite(args.suite, algorithms=lambda name: None)
    keys = {spec.key for spec in suite.runs()}
    mode = "written" if args.write else "dry run, nothing written: add --write"
    # a dry run only reads: the store is opened read-only (never switched to WAL mode)
    with ResultsStore(args.store, readonly=not args.write) as store:
        if action == "merge":
            if not Path(args.source).is_file():
                raise StoreError(f"{args.source}: no results store there")
            with ResultsStore(args.source, readonly=True) as source:
                actions = store.merge_from(source, keys, replace=args.replace, write=args.write)
            for what, (_, env, algo, seed, h) in actions:
                print(f"{what} {env}/{algo}/s{seed} ({h[:12]})")
            dropped = []
            if args.drop_superseded:
                # after the merge; on a dry run the runs it would copy are not there yet
                dropped = store.drop_superseded(suite.name, keys, write=args.write)
                for _, env, algo, seed, h in dropped:
                    print(f"drop {env}/{algo}/s{seed}: an older configuration ({h[:12]})")
            counts = {w: sum(a == w for a, _ in actions) for w in ("copy", "replace", "keep")}
            skipped = sum(a == "skip" for a, _ in actions)
            print(
                f"{counts['copy']} copied, {counts['replace']} replaced, {counts['keep']} kept, "
                f"{skipped} not runs of the current suite {suite.name!r}, {len(dropped)} "
                f"superseded dropped ({mode})"
            )
        elif action == "rekey":
            updates, lines = rekey_plan(store, suite, args.repo)
            print("\n".join(lines))
            if args.write:
                store.rekey(updates)
            print(f"{len(updates)} runs re-keyed ({mode})")
        elif action == "prune":
            dropped = store.drop_superseded(suite.name, keys, write=args.write)
            for _, env, algo, seed, h in dropped:
                verb = "dropped" if args.write else "would drop"
                print(f"{verb} {env}/{algo}/s{seed} ({h[:12]})")
            mode = "deleted" if args.write else "dry run, nothing deleted: add --write"
            print(f"{len(dropped)} superseded runs of suite {suite.name!r} ({mode})")
    return 0


# -- rekey --------------------------------------------------------------------------------
def _text_at(repo: Path, commit: str, rel: str) -> str | None:
    proc = subprocess.run(
        ["git", "-C", str(repo), "show", f"{commit}:{rel}"],
        capture_output=True,
        text=True,
        check=False,
    )
    return proc.stdout if proc.returncode == 0 else None


def _preset_content_of(text: str, name: str, algo: str, env_id: str) -> dict[str, Any] | None:
    """:func:`~switched_marl.bench.suite.preset_run_content` of a preset file's old text."""
    from switched_marl.bench.suite import SuiteError, preset_run_content

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / name
        path.write_text(text, encoding="utf-8")
        try:
            return preset_run_content(path, algo, env_id)
        except SuiteError:
            return None


def rekey_plan(
    store: ResultsStore, suite: Any, repo: Path | None = None
) -> tuple[list[tuple[int, str]], list[str]]:
    """``(run id, current config_hash)`` for the runs of ``suite`` whose configuration
    provably did not change (module docstring), and a line per stored run saying why.

    "Provably": the stored run config equals the current spec's, and the preset file and
    the card at the run's own commit determine the same run as they do now (the preset's
    resolved configs and the card without its documentation, as the run key hashes them).
    """
    from switched_marl.bench.suite import card_run_content, preset_file, preset_run_content
    from switched_marl.catalogue import card_path

    repo = repo or Path(__file__).resolve().parents[2]
    specs = {(s.env_id, s.algo, s.seed): s for s in suite.runs()}
    updates: list[tuple[int, str]] = []
    lines: list[str] = []
    for rec in store.runs(suite.name, with_curves=False):
        spec = specs.get((rec.env_id, rec.algo, rec.seed))
        label = f"{rec.env_id}/{rec.algo}/s{rec.seed} (run {rec.id})"
        if spec is None:
            lines.append(f"{label}: not a run of the current {suite.name} suite, left alone")
            continue
        if rec.config_hash == spec.config_hash:
            lines.append(f"{label}: already has the current key")
            continue
        if rec.config != json.loads(json.dumps(spec.config(), default=str)):
            lines.append(f"{label}: its run config differs from the current spec, left alone")
            continue
        at = (rec.git_commit or "").removesuffix("-dirty")
        preset = preset_file(spec)
        card = card_path(rec.env_id)
        same_preset = preset is None
        if preset is not None:
            rel_preset = _relative(preset, repo)
            then = _text_at(repo, at, rel_preset) if at and rel_preset else None
            same_preset = then is not None and _preset_content_of(
                then, preset.name, rec.algo, rec.env_id
            ) == preset_run_content(preset, rec.algo, rec.env_id)
        rel_card = _relative(card, repo)
        card_then = _text_at(repo, at, rel_card) if at and rel_card else None
        card_now = tomllib.loads(card.read_text(encoding="utf-8"))
        same_card = card_then is not None and card_run_content(
            tomllib.loads(card_then)
        ) == card_run_content(card_now)
        if not (same_preset and same_card):
            lines.append(f"{label}: preset or card at {at or '(no commit)'} differs, left alone")
            continue
        lines.append(f"{label}: same configuration at {at[:12]}: {rec.config_hash[:12]} -> "
                     f"{spec.config_hash[:12]}")  # fmt: skip
        updates.append((rec.id, spec.config_hash))
    return updates, lines


def _relative(path: Path, repo: Path) -> str | None:
    """``path`` relative to the checkout ``repo``; a card or preset of an installed package's
    data folder maps to its place in the checkout (``envs/``, ``algorithms/``)."""
    from switched_marl.catalogue import data_dir

    path = path.resolve()
    # the data folders first: an installed package's copy may itself lie inside the
    # checkout (a venv in it, as the README makes), where its path is not the file's
    for kind in ("envs", "algorithms"):
        try:
            return f"{kind}/{path.relative_to(data_dir(kind).resolve()).as_posix()}"
        except (ValueError, FileNotFoundError):
            continue
    try:
        return path.relative_to(repo.resolve()).as_posix()
    except ValueError:
        return None


# -- accounting ---------------------------------------------------------------------------
def processes(records: list[RunRecord]) -> list[dict[str, Any]]:
    """One entry per training process that stored ``records``: a lockstep group (its seeds,
    from each run's ``extra["lockstep"]``) or a plain run; its wall time is the sum of
    its runs' shares."""
    groups: dict[tuple[Any, ...], dict[str, Any]] = defaultdict(
        lambda: {"seeds": [], "wall_s": 0.0, "cpu_s": 0.0, "cpu_known": True, "failed": 0}
    )
    for r in sorted(records, key=lambda r: r.finished_at):
        lock = r.extra.get("lockstep") if isinstance(r.extra, dict) else None
        members = tuple(lock["seeds"]) if isinstance(lock, dict) and "seeds" in lock else None
        key = (r.suite, r.env_id, r.algo, r.git_commit, members or (r.seed,),
               None if members else r.id)  # fmt: skip
        g = groups[key]
        g.update(
            suite=r.suite,
            env=r.env_id,
            algo=r.algo,
            commit=(r.git_commit or "")[:8],
            lockstep=members is not None,
            load=r.machine.get("load_average"),
            finished=max(r.finished_at, g.get("finished", 0.0)),
        )
        g["seeds"].append(r.seed)
        g["wall_s"] += float(r.wall_time_s)
        cpu = r.extra.get("cpu_time_s") if isinstance(r.extra, dict) else None
        g["cpu_s"] += float(cpu or 0.0)
        g["cpu_known"] &= cpu is not None  # runs stored before CPU time was recorded
        g["cpu_model"] = (r.machine or {}).get("cpu")
        g["failed"] += r.status != "ok"
    return sorted(groups.values(), key=lambda g: g["finished"])


def accounting_markdown(store: ResultsStore, suite: str | None = None, workers: int = 2) -> str:
    """The measured wall and CPU times of the store's training processes as markdown."""
    from switched_marl.bench.runner import makespan

    records = store.runs(suite, with_curves=False)
    if not records:
        raise StoreError(f"{store.path}: no runs" + (f" of suite {suite!r}" if suite else ""))
    procs = processes(records)
    lines = [
        f"# Wall time of the stored training processes{f' of suite `{suite}`' if suite else ''}",
        "",
        f"Generated by `switched-marl store accounting{f' --suite {suite}' if suite else ''}` "
        "from this store; do not edit by hand.",
        f"Store: `{store.path.name}`, {len(records)} runs.",
        "",
        "| suite | env | algorithm | process | seeds | wall s | wall s per seed | CPU s "
        "| CPU s per seed | failed | git | load average at start |",
        "|---|---|---|---|---|---:|---:|---:|---:|---:|---|---|",
    ]
    for p in procs:
        seeds = sorted(p["seeds"])
        span = f"{seeds[0]}-{seeds[-1]}" if len(seeds) > 1 else str(seeds[0])
        kind = f"lockstep S={len(seeds)}" if p["lockstep"] else "plain"
        load = "/".join(f"{v:.2f}" for v in p["load"]) if p["load"] else "-"
        cpu, cpu_per = (
            (f"{p['cpu_s']:.0f}", f"{p['cpu_s'] / len(seeds):.0f}")
            if p["cpu_known"]
            else ("-", "-")
        )
        lines.append(
            f"| {p['suite']} | {p['env']} | {p['algo']} | {kind} | {span} | {p['wall_s']:.0f} | "
            f"{p['wall_s'] / len(seeds):.0f} | {cpu} | {cpu_per} | {p['failed']} | "
            f"{p['commit']} | {load} |"
        )
    times = [p["wall_s"] for p in procs]
    known = [p for p in procs if p["cpu_known"]]
    models = sorted({str(p.get("cpu_model")) for p in procs})
    span_s = makespan(times, workers)
    lines += [
        "",
        f"- Serial sum of the processes' wall times: **{sum(times):.0f} s "
        f"({sum(times) / 3600:.2f} h)**.",
        f"- The same processes on {workers} workers, longest first: **{span_s:.0f} s "
        f"({span_s / 3600:.2f} h)**. Each time was measured under the load it shows.",
        f"- CPU seconds of the training processes (one thread each; the cost on a shared "
        f"machine): **{sum(p['cpu_s'] for p in known):.0f} s "
        f"({sum(p['cpu_s'] for p in known) / 3600:.2f} CPU-h)** over the {len(known)} of "
        f"{len(procs)} processes that recorded it (`-`: stored before CPU time was recorded).",
        f"- CPU model{'s' if len(models) > 1 else ''}: {'; '.join(models)}.",
    ]
    return "\n".join(lines) + "\n"
