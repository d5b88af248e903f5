"""``deformpam sessions``: browse, summarise, export, import and check recorded sessions."""

from __future__ import annotations

import argparse
import json
import math
import time
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING

from rich.console import Console
from rich.table import Table

from console.choices import SESSIONS_ENV
from hardware.errors import UsageError

if TYPE_CHECKING:  # the store (numpy, SQLite) loads in the command that reads it, not for --help
    from sessions.summary import SessionSummary


def _add_root(p: argparse.ArgumentParser, default) -> None:
    p.add_argument("--sessions", dest="sessions_root", metavar="DIR", type=Path, default=default,
                   help=f"sessions root (default: ${SESSIONS_ENV}, else ./data/sessions)")


def _date(text: str) -> datetime:
    try:
        return datetime.fromisoformat(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a date/time (use YYYY-MM-DD or YYYY-MM-DDTHH:MM): {text!r}") from None


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sessions",
        help="list, show, summarise, export, import and check recorded sessions",
        description=(
            "Recorded sessions: every observation, candidate, decision, annotation, safety verdict and "
            "result of the cell, in a SQLite store with one .npz file per observation."
        ),
    )
    _add_root(p, None)
    ssub = p.add_subparsers(dest="sessions_cmd", metavar="SUBCOMMAND")
    s = ssub.add_parser("list", help="one line per session", description="List sessions, oldest first.")
    s.add_argument("--task", help="only this task's sessions")
    s.add_argument("--operator", help="only this operator's sessions")
    s.add_argument("--since", type=_date, help="created at or after this date (local time)")
    s.add_argument("--until", type=_date, help="created before this date (local time)")
    s.add_argument("--json", action="store_true", help="print a JSON list instead of a table")
    s.set_defaults(func=cmd_list)
    s = ssub.add_parser("show", help="one session: trials, metrics, decisions, annotation coverage, steps",
                        description="Show one session. ID may be any unique prefix of a session id.")
    s.add_argument("id", metavar="ID")
    s.add_argument("--trial", type=int, help="only this trial's steps")
    s.add_argument("--check-blobs", action="store_true", help="also read every observation file and report unreadable ones")
    s.add_argument("--json", action="store_true", help="print JSON instead of tables")
    s.set_defaults(func=cmd_show)
    s = ssub.add_parser(
        "compare", help="two evaluation sessions trial by trial: B − A with a 95 %% interval",
        description="Pair the trials of sessions A and B by their initial seed (evaluate both from the same "
                    "first seed, e.g. `deformpam run --headless --mode autonomous --trials 20 --seed 100020 "
                    "--policy SL [--dpo DPO]`) and compare their final metric: the mean of B − A with its "
                    "95 % Student-t interval, how many trials each side wins, and each side's successes. "
                    "Pairing cancels the spread between initial states, so a smaller difference becomes "
                    "visible than with two separate intervals. IDs may be unique prefixes.")
    s.add_argument("a", metavar="A", help="the baseline session (e.g. sl)")
    s.add_argument("b", metavar="B", help="the session compared with it (e.g. deformpam)")
    s.add_argument("--metric", choices=("iou", "coverage", "emd"),
                   help="final metric to compare (default: the task's success metric; EMD: lower is better)")
    s.add_argument("--json", action="store_true", help="print JSON instead of a table")
    s.set_defaults(func=cmd_compare)
    s = ssub.add_parser("stats", help="totals per task: sessions, trials, steps, decisions, annotation coverage",
                        description="Totals per task over the store (or one task / operator).")
    s.add_argument("--task", help="only this task")
    s.add_argument("--operator", help="only this operator's sessions")
    s.add_argument("--json", action="store_true", help="print JSON instead of a table")
    s.set_defaults(func=cmd_stats)
    s = ssub.add_parser(
        "export", help="write a session to a portable folder (npz per state + manifest.jsonl) or sessions to a "
                       "LeRobot v3.0 dataset",
        description="Export to DIR (new or empty); DIR/README.md documents the format. --format folder (the "
                    "default): one session, lossless, re-importable with `sessions import`. --format lerobot: "
                    "the trials of one or more sessions (or every session of --task) as a LeRobotDataset v3.0 "
                    "(parquet frames, meta/info.json describing every feature); fixed shapes: clouds resampled "
                    "to --points, candidates and auxiliary actions padded with masks. The store is only read.")
    s.add_argument("ids", metavar="ID", nargs="*", help="session id or unique prefix (lerobot: several may be given)")
    s.add_argument("dir", metavar="DIR", type=Path)
    s.add_argument("--format", choices=("folder", "lerobot"), default="folder",
                   help="folder (default): the portable session folder; lerobot: a LeRobotDataset v3.0")
    s.add_argument("--task", help="lerobot: every session of this task (with IDs: check that they are of it)")
    s.add_argument("--points", type=int, metavar="P",
                   help="lerobot: points per frame's cloud (default: the policy's fixed input size, 3000)")
    s.add_argument("--candidates", type=int, metavar="N",
                   help="lerobot: pad candidates to N (default: the most in the data, at least 8)")
    s.add_argument("--auxiliary", type=int, metavar="K",
                   help="lerobot: pad auxiliary actions to K (default: the most in the data, at least 9)")
    s.add_argument("--fps", type=int, default=1, help="lerobot: fps in info.json; timestamp = step / fps (default 1)")
    s.add_argument("--include-discarded", action="store_true",
                   help="lerobot: also export trials ended as re-recorded or discarded")
    s.add_argument("--no-video", action="store_true",
                   help="lerobot: leave the steps' camera frames out (by default, when every step has one, they "
                        "are the video feature observation.images.color; needs the video extra, PyAV)")
    s.add_argument("--force", action="store_true", help="lerobot: replace an earlier LeRobot export in DIR")
    s.add_argument("--json", action="store_true", help="print what was written as JSON")
    s.set_defaults(func=cmd_export)
    s = ssub.add_parser("import", help="add an exported session folder to the store (idempotent)",
                        description="Import an export folder. Importing it again adds nothing; conflicting content is refused.")
    s.add_argument("dir", metavar="DIR", type=Path)
    s.add_argument("--json", action="store_true", help="print what was added as JSON")
    s.set_defaults(func=cmd_import)
    s = ssub.add_parser(
        "check", help="integrity: SQLite, every blob's sha256, orphan blobs, temporary files, open trials",
        description="Check the whole store (reads every blob; read-only). Exit 0 when nothing needs attention, "
                    "1 when something does. --repair marks trials whose writer died as interrupted and removes "
                    "orphan blobs and temporary files, each only after verifying that no committed row refers "
                    "to it; missing or damaged blobs cannot be repaired.")
    s.add_argument("--repair", action="store_true", help="fix what can be fixed (needs a writable store)")
    s.add_argument("--json", action="store_true", help="print the report as JSON")
    s.set_defaults(func=cmd_check)
    for name in ("list", "show", "stats", "export", "import", "check"):
        _add_root(ssub.choices[name], argparse.SUPPRESS)  # --sessions also accepted after the subcommand
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


def _when(t: float | None) -> str:
    return "-" if t is None else time.strftime("%Y-%m-%d %H:%M", time.localtime(t))


def _m(d: dict | None, name: str, scale: float = 1.0) -> str:
    if not d or d.get(name) is None:
        return "-"
    return f"{d[name] * scale:.3f}" if scale == 1.0 else f"{d[name] * scale:.2f}"


def cmd_list(args: argparse.Namespace) -> int:
    from sessions import StoreNotFoundError, default_root, open_store
    from sessions.summary import summarize

    root = default_root(args.sessions_root)
    try:
        store = open_store(root, create=False, read_only=True)
    except StoreNotFoundError:
        if args.json:
            print("[]")
        else:
            Console().print(f"no sessions under {root}")
        return 0
    with store:
        infos = store.list_sessions(task=args.task, operator=args.operator, since=args.since, until=args.until)
        rows = []
        for info in infos:
            s = summarize(store, info.id)
            rows.append((info, s))
    if args.json:
        print(json.dumps([{"id": i.id, "task": i.task, "mode": i.mode.value, "operator": i.operator,
                           "created": i.created, "trials": len(s.trials), "steps": s.steps} for i, s in rows]))
        return 0
    print_list([(i.id, i.task, i.mode.value, i.operator, _when(i.created), str(len(s.trials)), str(s.steps),
                 str(s.coverage.with_a0), str(s.coverage.with_ranking)) for i, s in rows], root, Console())
    return 0


LIST_COLUMNS = ("id", "task", "mode", "operator", "created", "trials", "steps", "a0", "ranked")


def print_list(rows: list[tuple[str, ...]], root, console: Console) -> None:
    """A table where it fits a terminal; otherwise every value whole: tab-separated lines with a header
    in a pipe (``cut -f``, ``awk``), one block per session in a narrow terminal. (A table squeezed to
    80 columns showed every column but id and created as "…".)"""
    from rich.measure import Measurement

    t = Table(title=f"sessions in {root}")
    for c in LIST_COLUMNS:
        t.add_column(c, no_wrap=c in ("id", "created"), justify="right" if c in LIST_COLUMNS[5:] else "left")
    for r in rows:
        t.add_row(*r)
    if not console.is_terminal:
        for r in (LIST_COLUMNS, *rows):
            console.file.write("\t".join(r) + "\n")
        console.file.flush()
    elif Measurement.get(console, console.options.update_width(10_000), t).maximum <= console.width:
        console.print(t)
    else:
        console.print(f"sessions in {root}", highlight=False)
        for r in rows:
            named = [f"{k} {v}" for k, v in zip(LIST_COLUMNS[1:], r[1:], strict=True)]
            console.print(f"[bold]{r[0]}[/]", highlight=False)
            for part in (named[:3], named[3:]):  # operator / created: each line fits 80 columns
                console.print("  " + "  ".join(part), highlight=False)


def _step_json(st) -> dict:
    r = st.record
    chosen = r.decision.candidate
    return {
        "trial": st.key.trial, "index": st.key.index, "decision": r.decision.kind.value, "candidate": chosen,
        "n_candidates": len(r.candidates),
        "reward": None if r.rewards is None or chosen is None else r.rewards[chosen],
        "safety": [s.ok for s in r.safety], "executed_ok": None if r.execution is None else r.execution.ok,
        "metrics_after": None if r.metrics_after is None else {k: (v if v == v else None) for k, v in r.metrics_after.to_dict().items()},
        "stage1_revision": st.stage1_revision, "ranking_revision": st.ranking_revision,
        "has_a0": r.stage1 is not None and r.stage1.a0 is not None,
        "n_auxiliary": 0 if r.stage1 is None else len(r.stage1.auxiliary),
        "ranked": None if r.ranking is None else len(r.ranking.ranking),
    }


def _print_summary(console: Console, s: SessionSummary) -> None:
    i = s.info
    console.print(f"[bold]{i.id}[/bold]  task {i.task}  mode {i.mode.value}  operator {i.operator}  created {_when(i.created)}")
    console.print(f"code {i.code_version}  cell {i.cell_hash or '-'}  policy "
                  + (", ".join(f"{k}={v}" for k, v in i.policy.items()) or "-"))
    t = Table(title="trials")
    for c in ("trial", "seed", "steps", "outcome", "IoU start", "IoU end", "coverage end", "EMD end (cm)"):
        t.add_column(c, justify="right")
    for tr in s.trials:
        t.add_row(str(tr.index), "-" if tr.seed is None else str(tr.seed), str(tr.steps), tr.outcome or "open",
                  _m(tr.initial, "iou"), _m(tr.final, "iou"), _m(tr.final, "coverage"), _m(tr.final, "emd", 100.0))
    console.print(t)
    d = Table(title="decisions")
    for k in s.decisions:
        d.add_column(k, justify="right")
    d.add_row(*(str(v) for v in s.decisions.values()))
    console.print(d)
    c = s.coverage
    a = Table(title="annotation coverage (states with ...)")
    for col in ("states", "a0", "auxiliary", "aux actions", "ranking"):
        a.add_column(col, justify="right")
    a.add_row(*(str(v) for v in c.as_tuple()))
    console.print(a)


def cmd_show(args: argparse.Namespace) -> int:
    from sessions import open_store
    from sessions.summary import summarize

    with open_store(args.sessions_root, create=False, read_only=True) as store:
        sid = store.resolve_session_id(args.id)
        s = summarize(store, sid, check_blobs=args.check_blobs)
        steps = list(store.steps(sid, trial=args.trial, problems=[]))
    if args.json:
        print(json.dumps({**s.to_json(), "step_records": [_step_json(st) for st in steps]}))
        return 1 if s.problems else 0
    console = Console()
    _print_summary(console, s)
    t = Table(title="steps" if args.trial is None else f"steps of trial {args.trial}")
    for c in ("trial", "step", "decision", "N", "reward", "safe", "exec", "IoU", "cov", "EMD cm", "a0", "aux", "rank"):
        t.add_column(c, justify="right", no_wrap=True)
    for st in steps:
        j = _step_json(st)
        m = j["metrics_after"]
        safety = "".join("✓" if ok else "✗" for ok in j["safety"]) or "-"
        t.add_row(str(j["trial"]), str(j["index"]), st.record.decision.describe(), str(j["n_candidates"]),
                  "-" if j["reward"] is None else f"{j['reward']:+.3f}", safety,
                  "-" if j["executed_ok"] is None else ("ok" if j["executed_ok"] else "fail"),
                  _m(m, "iou"), _m(m, "coverage"), _m(m, "emd", 100.0), "✓" if j["has_a0"] else "-",
                  str(j["n_auxiliary"]), "-" if j["ranked"] is None else str(j["ranked"]))
    console.print(t)
    for p in s.problems:
        console.print(f"[red]unreadable:[/red] {p}")
    return 1 if s.problems else 0


def cmd_compare(args: argparse.Namespace) -> int:
    from console.experiments.compare import compare_sessions
    from sessions import open_store

    with open_store(args.sessions_root, create=False, read_only=True) as store:
        c = compare_sessions(store, args.a, args.b, args.metric)
    if args.json:
        print(json.dumps(c.to_json()))
        return 0
    console = Console()
    t = Table(title=f"{c.task}: final {c.metric}{' (lower is better)' if c.lower_is_better else ''}, "
                    f"{len(c.seeds)} trials paired by seed")
    for col in ("", "session", "mean", "successes", "trials better"):
        t.add_column(col, justify="right")
    n = len(c.seeds)
    t.add_row("A", c.session_a, f"{sum(c.final_a) / n:.3f}", f"{c.success_a} of {n}", str(c.a_better))
    t.add_row("B", c.session_b, f"{sum(c.final_b) / n:.3f}", f"{c.success_b} of {n}", str(c.b_better))
    console.print(t)
    half = f"{c.half:.3f}" if math.isfinite(c.half) else "n/a"
    console.print(f"B − A: {c.diff:+.3f} ± {half} (95 %, paired): {c.verdict}")
    if c.unpaired_a or c.unpaired_b:
        console.print(f"left out: {c.unpaired_a} trial(s) of A and {c.unpaired_b} of B whose seed the other lacks")
    return 0


def cmd_stats(args: argparse.Namespace) -> int:
    from sessions import StoreNotFoundError, default_root, open_store
    from sessions.summary import stats

    root = default_root(args.sessions_root)
    try:
        store = open_store(root, create=False, read_only=True)
    except StoreNotFoundError:
        result = []
    else:
        with store:
            result = stats(store, task=args.task, operator=args.operator)
    if args.json:
        print(json.dumps([r.to_json() for r in result]))
        return 0
    console = Console()
    t = Table(title=f"sessions in {root}, per task: counts and annotation coverage (states with ...)")
    for c in ("task", "sessions", "trials", "successes", "steps", "a0", "auxiliary", "aux actions", "ranking"):
        t.add_column(c, justify="right")
    d = Table(title="decisions per task")
    d.add_column("task", justify="right")
    for r in result:
        c = r.coverage
        t.add_row(r.task, str(r.sessions), str(r.trials), str(r.successes), str(r.steps),
                  str(c.with_a0), str(c.with_auxiliary), str(c.auxiliary_actions), str(c.with_ranking))
    for k in (result[0].decisions if result else {}):
        d.add_column(k, justify="right")
    for r in result:
        d.add_row(r.task, *(str(v) for v in r.decisions.values()))
    console.print(t)
    console.print(d)
    return 0


_LEROBOT_ONLY = ("task", "points", "candidates", "auxiliary", "include_discarded", "no_video", "force")


def cmd_export(args: argparse.Namespace) -> int:
    if args.format == "lerobot":
        return _export_lerobot(args)
    from sessions import export_session, open_store

    given = [f"--{k.replace('_', '-')}" for k in _LEROBOT_ONLY if getattr(args, k) not in (None, False)]
    if args.fps != 1:
        given.append("--fps")
    if given:
        raise UsageError(f"{', '.join(given)} apply to --format lerobot only")
    if len(args.ids) != 1:
        raise UsageError(f"the folder format exports one session: name exactly one ID (got {len(args.ids)}); "
                         "several sessions or a --task go to one dataset with --format lerobot")
    with open_store(args.sessions_root, create=False, read_only=True) as store:
        rep = export_session(store, store.resolve_session_id(args.ids[0]), args.dir)
    if args.json:
        print(json.dumps({"session": rep.session_id, "dir": str(rep.directory), "trials": rep.trials,
                          "steps": rep.steps, "annotations": rep.annotations, "events": rep.events}))
    else:
        Console().print(f"exported {rep.session_id}: {rep.trials} trials, {rep.steps} steps, "
                        f"{rep.annotations} annotation revisions to {rep.directory} (see its README.md)")
    return 0


def _export_lerobot(args: argparse.Namespace) -> int:
    from sessions import open_store
    from sessions.lerobot import DEFAULT_N_POINTS, LeRobotExportConfig, export_lerobot

    cfg = LeRobotExportConfig(n_points=DEFAULT_N_POINTS if args.points is None else args.points,
                              n_candidates=args.candidates, n_auxiliary=args.auxiliary, fps=args.fps,
                              include_discarded=args.include_discarded, video=not args.no_video)
    with open_store(args.sessions_root, create=False, read_only=True) as store:
        rep = export_lerobot(store, args.dir, sessions=args.ids, task=args.task, config=cfg, force=args.force)
    if args.json:
        print(json.dumps(rep.to_json()))
        return 0
    # plain lines, never wrapped: a path stays whole
    print(f"exported {len(rep.sessions)} session(s) ({', '.join(rep.sessions)}) as a LeRobot v3.0 dataset: "
            f"{rep.episodes} episodes, {rep.frames} frames, {rep.n_points} points per cloud, "
            f"{rep.n_candidates} candidate / {rep.n_auxiliary} auxiliary slots, "
            + (f"the colour frames as video ({rep.video_files} mp4 file(s)), " if rep.video_files else "")
            + f"to {rep.directory} (see its README.md and meta/info.json)")
    for s in rep.skipped_trials:
        print(f"left out: {s}")
    return 0


def cmd_import(args: argparse.Namespace) -> int:
    from sessions import import_session, open_store

    with open_store(args.sessions_root) as store:
        rep = import_session(store, args.dir)
    if args.json:
        print(json.dumps({"session": rep.session_id, "created_session": rep.created_session,
                          "trials_added": rep.trials_added, "steps_added": rep.steps_added,
                          "annotations_added": rep.annotations_added, "events_added": rep.events_added,
                          "unchanged": rep.unchanged}))
    elif rep.unchanged:
        Console().print(f"{rep.session_id} is already in the store: nothing to import")
    else:
        Console().print(f"imported {rep.session_id}: {rep.steps_added} steps, {rep.trials_added} trials, "
                        f"{rep.annotations_added} annotation revisions")
    return 0


def cmd_check(args: argparse.Namespace) -> int:
    from sessions import StoreCorruptError, StoreReadOnlyError, default_root, open_store

    root = default_root(args.sessions_root)
    try:
        store = open_store(root, create=False, read_only=not args.repair)
    except StoreCorruptError as exc:  # a problem found, reported like the others
        if args.json:
            print(json.dumps({"root": str(root), "ok": False, "sqlite": [str(exc)]}))
        else:
            print(f"SQLite: {exc}")
        return 1
    except StoreReadOnlyError:
        raise StoreReadOnlyError(
            f"cannot repair the session store at {root}: it is read-only, and --repair writes (it removes files "
            "and marks trials). `deformpam sessions check` without --repair reports on it as it is; make it "
            "writable to repair it."
        ) from None
    with store:
        repair = store.repair() if args.repair else None
        report = repair.after if repair is not None else store.check()
    if args.json:
        extra = {} if repair is None else {k: v for k, v in repair.to_json().items() if k != "after"}
        print(json.dumps({**report.to_json(), **extra}))
        return 0 if report.ok else 1
    _print_check(report, repair)
    return 0 if report.ok else 1


def _print_check(report, repair) -> None:
    """Plain lines, one finding each, never wrapped: a path stays whole for grep and cut."""
    say = print
    if repair is not None:
        for i in repair.interrupted:
            who = "" if i.writer is None else f", writer {i.writer.describe()}"
            say(f"marked interrupted: session {i.session_id} trial {i.trial} ({i.steps} committed steps kept{who})")
        for rel in repair.removed:
            say(f"removed: {rel}")
        for rel in repair.kept:
            say(f"kept (its process is alive and may still be writing it): {rel}")
        if not (repair.interrupted or repair.removed or repair.kept):
            say("nothing to repair")
    say(f"store {report.root}: SQLite {'intact' if not report.sqlite else 'DAMAGED'}, "
        f"{report.blobs_checked} blobs checked against their sha256")
    for m in report.sqlite:
        say(f"SQLite: {m}")
    for p in report.missing:
        say(f"missing blob: {p.path} ({p.owner})")
    for p in report.corrupt:
        say(f"damaged blob ({p.problem}): {p.path} ({p.owner})")
    for rel in report.orphans:
        say(f"orphan blob (no row refers to it): {rel}")
    for rel in report.temp_files:
        say(f"temporary file: {rel}")
    for t in report.open_trials:
        where = f"session {t.session_id} trial {t.trial} ({t.steps} steps)"
        if t.writer == "gone":
            say(f"open trial whose writer died: {where}: the next writable open (or --repair) marks it interrupted")
        elif t.writer == "live":
            say(f"being recorded: {where}" + ("" if t.holder is None else f" by {t.holder.describe()}"))
        else:
            say(f"left open at a clean close: {where} (resume continues it)")
    if report.ok:
        say("ok: nothing needs attention")
        return
    if report.repairable:
        say("`deformpam sessions check --repair` removes the orphan blobs and temporary files and marks the "
            "dead writers' trials interrupted")
    if report.missing or report.corrupt:
        say("missing or damaged blobs cannot be repaired: restore those files from a backup or an export "
            "(the other steps stay readable)")
    if report.sqlite:
        say("the database is damaged: move the store aside and restore it from a backup or an export")
