"""`epg` entry point: one sub-command per module listed in COMMANDS.

Each command module has `add_parser(subparsers) -> argparse.ArgumentParser` and
`run(args) -> int`. User mistakes raise EpgError: printed as one line, exit status 2. Any
other exception is a bug of ours: one line `epg: internal error: ...` and exit 1
(`EPG_DEBUG=1` shows the traceback); tests treat that line as a failure.
"""

from __future__ import annotations

import argparse
import contextlib
import difflib
import importlib
import os
import select
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from types import FrameType
from typing import Any

import epg
from epg.errors import EpgError
from epg.io.images import quiet_opencv
from epg.io.text import printable

INTERNAL_ERROR = "epg: internal error:"
"""How an unexpected exception is reported (tests look for it)."""

COMMANDS = [
    "epg.cli.demo_cmd",
    "epg.cli.build_cmd",
    "epg.cli.info_cmd",
    "epg.cli.thumbnails_cmd",
    "epg.cli.bag_cmd",
    "epg.cli.merge_cmd",
    "epg.cli.fleet_cmd",
    "epg.cli.align_cmd",
    "epg.cli.correct_cmd",
    "epg.cli.loops_cmd",
    "epg.cli.trajectory_cmd",
    "epg.cli.update_cmd",
    "epg.cli.changes_cmd",
    "epg.cli.cloud_cmd",
    "epg.cli.encoders_cmd",
    "epg.cli.weights_cmd",
    "epg.cli.embed_cmd",
    "epg.cli.world_cmd",
    "epg.cli.query_cmd",
    "epg.cli.ask_cmd",
    "epg.cli.navigate_cmd",
    "epg.cli.view_cmd",
    "epg.cli.serve_cmd",
    "epg.cli.index_cmd",
    "epg.cli.compress_cmd",
    "epg.cli.eval_cmd",
    "epg.cli.locate_cmd",
    "epg.cli.fit_vocab_cmd",
    "epg.cli.verify_cmd",
    "epg.cli.live_cmd",
    "epg.cli.ros2_cmd",
    "epg.cli.compact_cmd",
]


TERMINATE_GRACE_S = 0.5
"""After SIGTERM a command unwinds like Ctrl-C (finally blocks remove temporary files, exit 130);
whatever still holds the process this much later (a worker thread blocked in a read, which the
interpreter would wait for at exit, or a long C call in the main thread) does not: the process
ends then."""
_running: list[str] = []
_finishing: list[str] = []
_watcher: list[threading.Thread] = []
_terminated = threading.Event()
"""Set by SIGTERM: the `epg` process then ends as soon as its command has unwound (`main`)."""


def _raise_interrupt(signum: int, frame: FrameType | None) -> None:
    _terminated.set()
    raise KeyboardInterrupt


def _end_after_terminate(read_fd: int) -> None:
    """Watch the signal wake-up pipe: on SIGTERM, end the process after TERMINATE_GRACE_S if a
    command still runs (the signal is seen even while the main thread is inside C code); inside
    `finish_on_terminate` only once the block is done, or at a second SIGTERM."""
    while True:
        try:
            data = os.read(read_fd, 64)
        except OSError:
            return
        if not data:
            return
        if signal.SIGTERM in data:
            if _finishing and _second_terminate(read_fd):
                _end(f"{_running[-1] if _running else 'epg'}: terminated again while {_finishing[-1]}")
            time.sleep(TERMINATE_GRACE_S)
            if _running:
                _end(f"{_running[-1]}: terminated")


def _second_terminate(read_fd: int) -> bool:
    """Wait until every `finish_on_terminate` block is done (False) or another SIGTERM comes (True)."""
    while _finishing:
        ready, _, _ = select.select([read_fd], [], [], 0.05)
        if ready:
            try:
                if signal.SIGTERM in os.read(read_fd, 64):
                    return True
            except OSError:
                return False
    return False


def _end(line: str) -> None:
    os.write(2, f"{line}\n".encode())
    os._exit(130)


@contextlib.contextmanager
def finish_on_terminate(what: str) -> Iterator[None]:
    """A block that SIGTERM unwinds like Ctrl-C without the TERMINATE_GRACE_S cut: its cleanup
    (`epg serve` compacting its live maps, seconds) runs to its end, as Ctrl-C's does; a second
    SIGTERM ends the process at once (what kill -9 does: a live map's journal keeps every
    durable frame). `what` names the work for that message."""
    _finishing.append(what)
    try:
        yield
    finally:
        _finishing.remove(what)


def handle_terminate() -> Any:
    """SIGTERM ends every command within a second: KeyboardInterrupt in the main thread, and a
    watcher thread (on the signal wake-up fd) that ends the process if unwinding hangs. Returns
    the handler it replaced (None outside the main thread, where handlers cannot be set), for
    `run_command` to put back: a program that calls `main()` keeps its own SIGTERM handling."""
    if threading.current_thread() is not threading.main_thread():
        return None
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    if _watcher:
        return previous
    read_fd, write_fd = os.pipe()
    os.set_blocking(write_fd, False)
    try:
        signal.set_wakeup_fd(write_fd, warn_on_full_buffer=False)
    except ValueError:
        os.close(read_fd)
        os.close(write_fd)
        return
    thread = threading.Thread(target=_end_after_terminate, args=(read_fd,), name="epg-sigterm",
                              daemon=True)
    thread.start()
    _watcher.append(thread)
    return previous


class OneLineErrorParser(argparse.ArgumentParser):
    """Reports a usage mistake as one line (`epg build: error: ...`) and exits with 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {printable(message)} (see '{self.prog} --help')\n")


class VersionAction(argparse.Action):
    """`--version`: the installed version, looked up only when asked (`epg.__version__`)."""

    def __init__(self, option_strings: Sequence[str], dest: str = argparse.SUPPRESS,
                 default: str = argparse.SUPPRESS, help: str = "show epg's version and exit") -> None:
        super().__init__(option_strings, dest, nargs=0, default=default, help=help)

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace,
                 values: Any, option_string: str | None = None) -> None:
        parser.exit(message=f"epg {epg.__version__}\n")


def command_name(module_name: str) -> str:
    """The sub-command a module of COMMANDS defines: epg.cli.fit_vocab_cmd -> fit-vocab."""
    return module_name.rsplit(".", 1)[1].removesuffix("_cmd").replace("_", "-")


def requested_command(argv: Sequence[str]) -> str | None:
    """The sub-command named by `argv` (its first word that is not an option), if it is one."""
    first = next((a for a in argv if not a.startswith("-")), None)
    return first if first in {command_name(m) for m in COMMANDS} else None


def command_parser(parser: argparse.ArgumentParser, args: argparse.Namespace) -> argparse.ArgumentParser:
    """The parser of the (sub)command `args` chose: the deepest sub-command named in it."""
    while True:
        chosen = [action.choices[getattr(args, action.dest)] for action in parser._actions
                  if isinstance(action, argparse._SubParsersAction)
                  and getattr(args, action.dest, None) in action.choices]
        if not chosen:
            return parser
        parser = chosen[0]


def unrecognized_message(parser: argparse.ArgumentParser, extras: Sequence[str]) -> str:
    """argparse's "unrecognized arguments" for `parser`, naming the closest flag of that command
    when one looks like a mistyped flag (`--k 5` -> `-k`, `--jsn` -> `--json`): Python 3.11's
    argparse suggests nothing."""
    flag = next((a.split("=", 1)[0] for a in extras if a.startswith("-") and a.lstrip("-")
                 and not a.lstrip("-")[0].isdigit()), None)
    if flag is None:
        return f"unrecognized arguments: {' '.join(extras)}"
    options = [o for action in parser._actions if action.help != argparse.SUPPRESS
               for o in action.option_strings]
    closest = difflib.get_close_matches(flag, options, n=1, cutoff=0.6)
    return f"unrecognized flag {flag}" + (f" (did you mean {closest[0]}?)" if closest else "")


def parse_command_line(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """The parsed command line (only the named sub-command's module imported); usage mistakes
    exit with 2 after one line on stderr."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = make_parser(requested_command(argv))
    args, extras = parser.parse_known_args(argv)
    if extras:
        command = command_parser(parser, args)
        command.error(unrecognized_message(command, extras))
    return args


def make_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The epg parser; with `command`, only that sub-command's module is imported (what it
    needs and nothing more: `epg info` loads no model library, a cold query no demo)."""
    parser = OneLineErrorParser(
        prog="epg", description="Embedding Pose Graphs: build, query and evaluate compact maps.")
    parser.add_argument("--version", action=VersionAction)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module_name in COMMANDS:
        if command is not None and command_name(module_name) != command:
            continue
        module = importlib.import_module(module_name)
        module.add_parser(sub).set_defaults(_run=module.run)
    return parser


def run_command(name: str, run: Callable[[], int | None]) -> int:
    """Run a command the way every epg entry point does: a user error is one line on stderr
    and exit 2, Ctrl-C or SIGTERM exit 130 (SIGTERM within a second: `handle_terminate`), a
    closed output pipe is not an error."""
    previous = handle_terminate()
    quiet_opencv()
    _running.append(name)
    try:
        return int(run() or 0)
    except EpgError as exc:
        print(f"{name}: error: {printable(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{name}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # output piped into a reader that stopped early (`| head`)
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except Exception as exc:
        if os.environ.get("EPG_DEBUG") == "1":
            traceback.print_exc()
        where = traceback.extract_tb(exc.__traceback__)[-1] if exc.__traceback__ else None
        at = f" at {os.path.basename(where.filename)}:{where.lineno}" if where else ""
        print(f"{INTERNAL_ERROR} {type(exc).__name__}: {printable(exc)}{at} "
              f"(EPG_DEBUG=1 shows the traceback)", file=sys.stderr)
        return 1
    finally:
        _running.remove(name)
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the exit status (0 ok, 1 internal error, 2 user error, 130 interrupted).
    As the `epg` program (no `argv`), a command that SIGTERM interrupted ends the process once it
    has unwound, without the interpreter's teardown: its last garbage collection (torch's objects,
    once a build imported it) took 1-8 s on a loaded machine, past section 22's second."""
    args = parse_command_line(argv)
    status = run_command(f"epg {args.command}", lambda: args._run(args))
    if argv is None and _terminated.is_set():
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(status)
    return status


if __name__ == "__main__":
    # `python -m epg.cli.main` runs this file as __main__; the commands import epg.cli.main,
    # and its SIGTERM state (`finish_on_terminate`) must be the one the watcher reads
    from epg.cli import main as cli

    sys.exit(cli.main())
