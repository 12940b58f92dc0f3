"""What the entry points tell a user: every flag a message suggests exists, help exits 0 and
cites nothing outside the repository, Ctrl-C and a killed parent stop cleanly, and an unfinished
synthetic dataset says how to finish it."""
from __future__ import annotations

import ast
import dataclasses
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import ml_collections
import pytest

from _cli import ENTRY_POINTS, REPO, run_cli, start_cli

import configs
from featnet_jax.errors import UserError
from featnet_jax.sim.completion import MARKER, SETTINGS, unfinished_message
from featnet_jax.sim.presets import PRESETS

#: ``--set field=...``, ``--config.field``, ``--flag`` in a message (lower-case names only:
#: ``--set FIELD=VALUE`` and ``--data_dir=FOLDER`` hold placeholders, not names)
SUGGESTION = re.compile(r"(?<![\w-])--(?:set[ =](?P<set>[a-z_][\w.]*)=|config\.(?P<config>"
                        r"[a-z_][\w.]*)|(?P<flag>[a-z_]\w*))")
#: library modules whose messages suggest flags -> the entry points those flags belong to
SUGGESTION_TARGETS = {
    "featnet_jax/acceptance.py": ("register",),                        # issue 26
    "featnet_jax/bin_columns.py": ("register", "extract", "visualize"),
    "experiments/_preparation.py": ("register", "extract", "visualize"),   # issue 19
    "featnet_jax/checkpointing.py": ("train",),
    "featnet_jax/datasets/validation_source.py": ("train",),
    "featnet_jax/pipeline.py": ("register", "extract", "visualize"),
    "featnet_jax/preparation.py": ("register", "extract", "visualize"),  # issue 18: one for all
    "featnet_jax/pretrained.py": ("register", "evaluate", "extract", "visualize"),
    "featnet_jax/sharding.py": ("train",),
    "featnet_jax/sim/completion.py": ("make_synthetic",),
    "featnet_jax/sim/generate.py": ("make_synthetic",),
    "featnet_jax/sim/mixture.py": ("make_mixture",),                     # issue 19
    "featnet_jax/train_config.py": ("train",),
    "featnet_jax/train_loop.py": ("train",),
    "featnet_jax/loop_closure/closure.py": ("loop_closure",),              # issue 29
    "featnet_jax/loop_closure/engine.py": ("loop_closure",),
    "featnet_jax/loop_closure/scan_cache.py": ("loop_closure",),
    "experiments/_cli.py": tuple(ENTRY_POINTS),
}
#: modules whose ``--names`` are not suggestions to a user
NOT_SUGGESTIONS = {"featnet_jax/xla_options.py": "it builds XLA_FLAGS (XLA's flags, not ours)"}

# Imports each entry point in turn (its absl flags removed before the next one: they share
# names), records its flags, the exit status of each help flag through experiments._cli's
# parser, and its help texts; for sim_stats also the message without the real example pair.
DRIVER = r"""
import contextlib, importlib, io, json, sys
from absl import app, flags
FLAGS = flags.FLAGS
app.define_help_flags()
base = set(FLAGS)
out = {}
for name in sys.argv[2:]:
    for f in set(FLAGS) - base:
        delattr(FLAGS, f)
    for m in [m for m in sys.modules if m == "experiments" or m.startswith("experiments.")]:
        del sys.modules[m]
    module = importlib.import_module("experiments." + name)
    from experiments import _cli
    status = {}
    for h in ("--help", "--helpshort", "--helpfull"):
        FLAGS.unparse_flags()
        with contextlib.redirect_stdout(io.StringIO()):
            try:
                _cli.parse_flags([name, h])
                status[h] = "no exit"
            except SystemExit as e:
                status[h] = e.code
    FLAGS.unparse_flags()
    probe = None
    if name == "sim_stats":
        from featnet_jax.errors import UserError
        FLAGS([name, "--real_dir=" + sys.argv[1]])
        try:
            module.main([name])
        except UserError as e:
            probe = str(e)
        FLAGS.unparse_flags()
    out[name] = {"flags": sorted(FLAGS), "help_status": status, "probe": probe,
                 "help_text": "\n".join([module.__doc__ or ""] +
                                        [FLAGS[f].help or "" for f in set(FLAGS) - base])}
print("RESULT " + json.dumps(out))
"""


@pytest.fixture(scope="module")
def entry_points(tmp_path_factory) -> dict:
    missing = tmp_path_factory.mktemp("no_example") / "example_data"
    r = subprocess.run([sys.executable, "-c", DRIVER, str(missing), *ENTRY_POINTS], cwd=REPO,
                       capture_output=True, text=True, timeout=600,
                       env=dict(os.environ, JAX_PLATFORMS="cpu"))
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.split("RESULT ")[-1])


def _docstring_ids(tree: ast.AST) -> set[int]:
    return {id(n.body[0].value) for n in ast.walk(tree)
            if isinstance(n, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef))
            and n.body and isinstance(n.body[0], ast.Expr)
            and isinstance(n.body[0].value, ast.Constant)}


def _flag_definition_ids(tree: ast.AST) -> set[int]:
    """Nodes inside ``flags.DEFINE_*(...)`` calls (flag help is not a message)."""
    ids = set()
    for n in ast.walk(tree):
        if isinstance(n, ast.Call):
            f = n.func
            if (f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", "")).startswith("DEFINE"):
                ids.update(id(m) for m in ast.walk(n))
    return ids


def message_texts(path: Path):
    """``(line, text)`` of every string literal of a module but its docstrings and flag help;
    an f-string's fields become ``{}``."""
    tree = ast.parse(path.read_text())
    skip = _docstring_ids(tree) | _flag_definition_ids(tree)
    for n in ast.walk(tree):
        if id(n) in skip:
            continue
        if isinstance(n, ast.JoinedStr):
            skip.update(id(v) for v in n.values)
            yield n.lineno, "".join(v.value if isinstance(v, ast.Constant) else "{}"
                                    for v in n.values)
        elif isinstance(n, ast.Constant) and isinstance(n.value, str):
            yield n.lineno, n.value


def config_fields() -> set[str]:
    """Dotted names of every field of every training config (what ``--set`` accepts)."""
    def walk(cfg, prefix=""):
        for k, v in cfg.items():
            yield prefix + k
            if isinstance(v, ml_collections.ConfigDict):
                yield from walk(v, prefix + k + ".")
    return {f for name in configs.CONFIGS for f in walk(configs.get_config(name))}


def test_suggested_flags_exist(entry_points):
    fields = config_fields()
    problems, seen = [], 0
    for path in sorted((REPO / "featnet_jax").rglob("*.py")) + sorted(
            (REPO / "experiments").glob("*.py")):
        rel = path.relative_to(REPO).as_posix()
        if rel in NOT_SUGGESTIONS:
            continue
        targets = ((path.stem,) if path.parent.name == "experiments" and path.stem in ENTRY_POINTS
                   else SUGGESTION_TARGETS.get(rel))
        for line, text in message_texts(path):
            for m in SUGGESTION.finditer(text):
                seen += 1
                where = f"{rel}:{line}: {m.group(0)!r}"
                if targets is None:
                    problems.append(f"{where}: add {rel} to SUGGESTION_TARGETS")
                elif m.group("config"):
                    problems.append(f"{where}: --config.FIELD exists only with --config=FILE; "
                                    f"suggest --set {m.group('config')}=...")
                elif m.group("set"):
                    if "set" not in entry_points[targets[0]]["flags"] or m.group("set") not in fields:
                        problems.append(f"{where}: no config field {m.group('set')}")
                else:
                    problems += [f"{where}: experiments.{t} has no flag --{m.group('flag')}"
                                 for t in targets if m.group("flag") not in entry_points[t]["flags"]]
    assert seen > 30, "the scan found (almost) no suggestions: is SUGGESTION still right?"
    assert not problems, "\n".join(problems)


def test_help_flags_exit_zero(entry_points):
    for name, res in entry_points.items():
        assert res["help_status"] == {"--help": 0, "--helpshort": 0, "--helpfull": 0}, name
        tree = ast.parse((REPO / "experiments" / f"{name}.py").read_text())
        calls = {n.func.id for n in ast.walk(tree)
                 if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)}
        assert "run_main" in calls, f"experiments.{name} does not start through _cli.run_main"
    r = run_cli("register", "--help")                        # the real command, end to end
    assert r.returncode == 0 and "--src" in r.stdout, r.stderr


def test_help_cites_nothing_outside_the_repository(entry_points):
    for name, res in entry_points.items():
        assert "REFERENCE.md" not in res["help_text"], name


def test_sim_stats_without_the_real_pair(entry_points):
    msg = entry_points["sim_stats"]["probe"]
    assert msg and "example_data/oxford_270.bin: the real example pair is not there" in msg
    assert "--real_dir" in msg and "--data" in msg


def _settings(preset: str, seed: int) -> str:
    return json.dumps({"version": 2, "seed": seed,
                       "preset": dataclasses.asdict(PRESETS[preset])}, sort_keys=True)


def test_unfinished_dataset_says_how_to_finish(tmp_path):
    from featnet_jax.train_loop import train_and_evaluate

    data = tmp_path / "synth"
    (data / "train").mkdir(parents=True)
    (data / SETTINGS).write_text(_settings("tiny", 5) + "\n")
    msg = unfinished_message(data)
    assert msg.startswith(f"{data}: the synthetic dataset is incomplete (no {MARKER} marker")
    assert f"`python -m experiments.make_synthetic --preset=tiny --seed=5 --out={data}`" in msg
    config = configs.get_config("tiny")
    config.data_dir = str(data)
    with pytest.raises(UserError) as e:
        train_and_evaluate(config, tmp_path / "run", progress=False)
    assert str(e.value) == msg and "needs exact poses" not in msg
    (data / MARKER).write_text("{}\n")
    assert unfinished_message(data) is None                  # finished
    assert unfinished_message(tmp_path) is None              # not made by the simulator


def _children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        try:
            if d.name.isdigit() and int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(d.name))
        except (OSError, IndexError, ValueError):
            pass
    return out


def _wait(condition, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.2)


def _group_alive(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
        return True
    except ProcessLookupError:
        return False


#: the dataset interrupted (seconds of work)
_SIGNAL_PRESET = "tiny"
#: tries before a signal arrives in time (an attempt that finished first is redone;
#: StopIteration fails the test when none is interrupted)
_SIGNAL_ATTEMPTS = 3


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc and PR_SET_PDEATHSIG")
def test_make_synthetic_ctrl_c_and_kill(tmp_path):
    """Ctrl-C (SIGINT to the process group, as a terminal sends it) stops with one line and
    status 130; a parent killed with SIGKILL takes its pool workers with it, without
    BrokenPipeError tracebacks; the folder is then an unfinished dataset."""
    attempts = iter(range(_SIGNAL_ATTEMPTS))
    for sig in (signal.SIGINT, signal.SIGKILL):
        while True:
            # a fresh folder per attempt: an attempt finished (status 0) before the signal
            # arrives tells nothing, so it is redone
            out = tmp_path / f"synth_{next(attempts)}"
            args = (f"--preset={_SIGNAL_PRESET}", f"--out={out}", "--workers=2")
            log = out.with_suffix(".stderr.txt")
            with open(log, "w") as err:
                p = start_cli("make_synthetic", *args, stderr=err)
                try:
                    _wait(lambda: len(_children(p.pid)) >= 2, 120, "the pool's workers")
                    os.killpg(p.pid, signal.SIGINT) if sig == signal.SIGINT else p.kill()
                    p.wait(timeout=60)
                    _wait(lambda: not _group_alive(p.pid), 30, "the workers to end")
                finally:
                    if _group_alive(p.pid):
                        os.killpg(p.pid, signal.SIGKILL)
            if not (p.returncode == 0 and (out / "COMPLETE").exists()):
                break
        text = log.read_text()
        assert "Traceback" not in text and "BrokenPipeError" not in text, text
        if sig == signal.SIGINT:
            assert p.returncode == 130
            lines = [ln for ln in text.replace("\r", "\n").splitlines() if "interrupted" in ln]
            assert len(lines) == 1 and lines[0].endswith(
                "interrupted (Ctrl-C); the same command resumes the dataset, keeping what is "
                "already written"), text
        else:
            assert p.returncode == -signal.SIGKILL
    assert f"--preset={_SIGNAL_PRESET} --seed=0" in unfinished_message(out)
