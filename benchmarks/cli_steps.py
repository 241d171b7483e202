"""The pipeline driven through the `tipsense` command line, one step at a time, for the accuracy
benchmarks: each step writes one folder or one JSON file under a work directory and is skipped
when an earlier run completed it, so a long benchmark resumes where it stopped.

Steps talk to tipsense only through its CLI and the files it documents (docs/formats.md), so the
benchmarks keep working while the package's modules move. Each step is its own process: where the
system can fork, a child of this process that has the heavy libraries imported already (torch,
its compiler front end that the optimisers load, pandas, scikit-learn: about 4.5 s of every
training's start-up here), else a fresh `python -m tipsense.cli` (or `python SCRIPT` for a
benchmark script of this folder).
"""

from __future__ import annotations

import importlib
import importlib.util
import json
import os
import runpy
import shutil
import subprocess
import sys
import tempfile
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

from tipsense.fsutil import write_text_atomic

BENCHMARKS = Path(__file__).resolve().parent
DONE_SUFFIX = ".done.json"  # beside a step's folder: the command that completed it and its seconds


def done_record(path: Path) -> Path:
    """The record of a completed step: a JSON step's own file, a folder step's ``NAME.done.json``."""
    return path if path.suffix == ".json" else path.with_name(path.name + DONE_SUFFIX)


def tipsense_command() -> list[str]:
    """How to call the CLI from here: this interpreter's ``-m tipsense.cli``, or the ``tipsense``
    script installed beside it when the module cannot be found."""
    if importlib.util.find_spec("tipsense.cli") is not None:
        return [sys.executable, "-m", "tipsense.cli"]
    script = Path(sys.executable).with_name("tipsense")
    if script.exists():
        return [str(script)]
    sys.exit(f"cannot run tipsense: neither `{sys.executable} -m tipsense.cli` nor {script} exists")


def last_json_line(stdout: str, what: str) -> dict:
    """The JSON object a `--json` command prints as its last line."""
    lines = [line for line in stdout.splitlines() if line.strip()]
    if not lines:
        raise StepFailed(f"{what}: printed nothing, expected a JSON line")
    try:
        return json.loads(lines[-1])
    except json.JSONDecodeError as e:
        raise StepFailed(f"{what}: last line is not JSON ({e}): {lines[-1][:200]}") from None


class StepFailed(RuntimeError):
    """A pipeline command exited non-zero or printed something unreadable."""


# Imported once by the benchmark so that every forked step starts with them (importing is no work
# torch does on threads, so forking after it is safe); any of them missing is simply not preloaded.
# torch and what builds on it (2 s) for every verb but `simulate`, which never imports them (a
# benchmark whose first step fails does not wait for them), and torch's compiler front end (2 s
# more) only for the verbs that build an optimiser.
PRELOAD = ("pandas", "pyarrow.parquet", "scipy.signal", "av", "tipsense.cli")
PRELOAD_TORCH = ("torch", "kornia.augmentation", "sklearn.decomposition")
PRELOAD_FOR = {"simulate": (), "train": PRELOAD_TORCH + ("torch._dynamo",)}


def _preload(verb: str) -> None:
    for name in PRELOAD + PRELOAD_FOR.get(verb, PRELOAD_TORCH):
        if name not in sys.modules:
            try:
                importlib.import_module(name)
            except ImportError:
                pass


def run_forked(args: list[str], env: dict[str, str], threads: int, script: Path | None = None) -> subprocess.CompletedProcess:
    """``tipsense ARGS`` (or, given ``script``, ``python SCRIPT ARGS``) in a forked child of this
    process: its own memory, exit code and output (read back as text), as ``subprocess.run(...,
    capture_output=True, text=True)`` gives them."""
    _preload(args[0] if args and script is None else "")
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        sys.stdout.flush()
        sys.stderr.flush()
        pid = os.fork()
        if pid == 0:  # the child: never returns into the benchmark
            code = 1
            try:
                os.dup2(out.fileno(), 1)
                os.dup2(err.fileno(), 2)
                os.environ.clear()
                os.environ.update(env)
                from threadpoolctl import threadpool_limits

                # the environment's thread counts were read when this process imported them
                if "torch" in sys.modules:
                    sys.modules["torch"].set_num_threads(threads)
                threadpool_limits(threads)
                if script is None:
                    from tipsense.cli import app

                    app(args=args, prog_name="tipsense")
                else:  # as `python SCRIPT ARGS` runs it
                    sys.argv = [str(script), *args]
                    sys.path.insert(0, str(script.parent))
                    runpy.run_path(str(script), run_name="__main__")
                code = 0
            except SystemExit as e:
                code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
                if isinstance(e.code, str):
                    print(e.code, file=sys.stderr)
            except BaseException:  # noqa: BLE001 - the child reports everything, as a process would
                traceback.print_exc()
            finally:
                sys.stdout.flush()
                sys.stderr.flush()
                os._exit(code)
        _, status = os.waitpid(pid, 0)
        code = os.waitstatus_to_exitcode(status)
        texts = []
        for f in (out, err):
            f.seek(0)
            texts.append(f.read().decode("utf-8", "replace"))
    return subprocess.CompletedProcess([*([sys.executable, str(script)] if script else ["tipsense"]), *args], code, *texts)


@dataclass
class Steps:
    """Runs CLI commands as resumable steps, with ``threads`` torch/BLAS threads each, printing
    one progress line per step to stderr."""

    threads: int = 1
    verbose: bool = True
    seconds: float = 0.0  # wall time of the steps actually run (not the skipped ones)

    def _env(self) -> dict[str, str]:
        env = dict(os.environ)
        for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
            env[var] = str(self.threads)
        return env

    def say(self, text: str) -> None:
        if self.verbose:
            print(text, file=sys.stderr, flush=True)

    def _run(self, argv: list[str], what: str) -> tuple[str, float]:
        self.say(f"  {what} ...")
        t0 = time.perf_counter()
        prefix = tipsense_command()
        if hasattr(os, "fork") and argv[:len(prefix)] == prefix:
            p = run_forked([str(a) for a in argv[len(prefix):]], self._env(), self.threads)
        elif hasattr(os, "fork") and len(argv) > 1 and argv[0] == sys.executable and str(argv[1]).endswith(".py"):
            p = run_forked([str(a) for a in argv[2:]], self._env(), self.threads, script=Path(argv[1]))
        else:
            p = subprocess.run(argv, capture_output=True, text=True, env=self._env())
        took = time.perf_counter() - t0
        self.seconds += took
        if p.returncode != 0:
            tail = "\n".join((p.stderr or p.stdout).strip().splitlines()[-15:])
            raise StepFailed(f"{what} failed (exit {p.returncode}): {' '.join(map(str, argv))}\n{tail}")
        self.say(f"  {what}: {took:.0f} s")
        return p.stdout, took

    def cli(self, *args) -> list[str]:
        return [*tipsense_command(), *map(str, args)]

    def _fresh(self, record: Path, after: tuple[Path, ...]) -> bool:
        """Whether ``record`` exists and is newer than the records of the steps it was made from
        (a step redone since then makes everything computed from it stale)."""
        if not record.is_file():
            return False
        made = record.stat().st_mtime_ns
        return all(not done_record(p).is_file() or done_record(p).stat().st_mtime_ns <= made for p in after)

    def folder(self, folder: Path, argv: list[str], what: str, *, after: tuple[Path, ...] = ()) -> Path:
        """Run ``argv``, which writes ``folder``, unless a completed run of it is recorded (and is
        newer than the steps in ``after``). A folder left without its record (an interrupted
        step) or made from a redone step is removed and made again."""
        done = done_record(folder)
        if folder.exists() and self._fresh(done, after):
            self.say(f"  {what}: done earlier ({folder})")
            return folder
        done.unlink(missing_ok=True)
        if folder.exists():
            shutil.rmtree(folder)
        folder.parent.mkdir(parents=True, exist_ok=True)
        _, took = self._run(argv, what)
        write_text_atomic(done, json.dumps({"command": argv, "seconds": took}) + "\n")
        return folder

    def json(self, path: Path, argv: list[str], what: str, *, after: tuple[Path, ...] = ()) -> dict:
        """The last JSON line of ``argv``, kept in ``path`` and read back instead of running again
        while it is newer than the steps in ``after``."""
        if self._fresh(path, after):
            self.say(f"  {what}: done earlier ({path})")
            return json.loads(path.read_text())["result"]
        path.parent.mkdir(parents=True, exist_ok=True)
        stdout, took = self._run(argv, what)
        result = last_json_line(stdout, what)
        write_text_atomic(path, json.dumps({"command": argv, "seconds": took, "result": result}) + "\n")
        return result

    def step_seconds(self, path: Path) -> float | None:
        """The recorded wall time of a completed step (a folder or a JSON file), when recorded."""
        record = done_record(path) if path.is_dir() else path
        try:
            return float(json.loads(record.read_text())["seconds"])
        except (OSError, KeyError, ValueError):
            return None


def n_train(takes: int) -> int:
    """Training takes of tipsense's trajectory split of ``takes`` takes (60/20/20, at least one
    take each in val and test; tipsense.data's rule, restated for sizing studies)."""
    part = max(1, round(0.2 * takes))
    return takes - 2 * part


def takes_for_training(wanted: int) -> int:
    """The fewest takes whose trajectory split trains on exactly ``wanted`` takes."""
    for takes in range(3, 4 * wanted + 8):
        if n_train(takes) == wanted:
            return takes
    raise ValueError(f"no study size trains on exactly {wanted} takes")
