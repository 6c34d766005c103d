"""README.md runs: every ```python block is executed, every make/python command line is checked.

Each Python block runs as it stands, in its own process from the repository root (so each must be
self-contained; the process is forked from a server that has imported torch), with one
substitution: ``data/stewart.h5`` becomes a tiny generated dataset, so that the test needs neither
the default dataset nor its minutes of simulation. A block that needs something this checkout lacks
fails here, by design.

Command lines (in ```bash blocks and in inline code) that start with ``make`` or ``python`` are
checked without running them (an inline span that only names a script or module, with no
arguments, needs only to exist): a make target must be in the Makefile; a ``python SCRIPT`` or
``python -m MODULE`` must exist, and its ``main(argv)`` must get past its argument parser with the
README's options (the parse is the last thing that runs: ``parse_args`` is stopped right after it
parsed); ``configs/…`` files named must exist. README placeholders are read as values: ``[…]``
optional parts are taken, ``a|b`` as ``a``, ``N`` as ``2``, ``...``/``…`` dropped.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import re
import shlex
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text(encoding="utf-8")


def python_blocks(text: str = README) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", text, flags=re.MULTILINE | re.DOTALL)


def command_lines(text: str = README) -> list[str]:
    """``make …`` and ``python …`` command lines of ```bash blocks (continuations joined, comments cut)
    and of inline code spans."""
    lines = []
    for block in re.findall(r"^```(?:bash|sh|console)\n(.*?)^```", text, flags=re.MULTILINE | re.DOTALL):
        for line in block.replace("\\\n", " ").splitlines():
            lines.append(" ".join(line.split(" #")[0].split()))
    return [line for line in lines + inline_commands(text) if re.match(r"(make|python) ", line)]


def inline_commands(text: str = README) -> list[str]:
    """The inline code spans of the prose (outside code blocks)."""
    prose = re.sub(r"^```.*?^```", "", text, flags=re.MULTILINE | re.DOTALL)
    return [" ".join(span.split()) for span in re.findall(r"`([^`]+)`", prose)]


def _tokens(line: str) -> list[str]:
    out = []
    for tok in shlex.split(line.replace("[", " ").replace("]", " ")):
        if tok in ("...", "…"):
            continue
        out.append("2" if tok == "N" else tok.split("|")[0])
    return out


class _Parsed(Exception):
    pass


def _parse_only(main, argv: list[str], monkeypatch) -> None:
    """Run ``main(argv)`` until its argument parser has parsed ``argv``; argparse errors fail the test."""
    real = argparse.ArgumentParser.parse_args

    def parse_then_stop(self, args=None, namespace=None):
        real(self, args, namespace)
        raise _Parsed

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", parse_then_stop)
    try:
        main(argv)
    except _Parsed:
        return
    except SystemExit as exc:
        pytest.fail(f"{argv}: the parser refused it (exit {exc.code})")
    pytest.fail(f"{argv}: main returned without parsing its arguments")


def _script_main(args: list[str]):
    """The ``main`` of ``python SCRIPT …`` / ``python -m MODULE …`` and the arguments it gets."""
    if args[0] == "-m":
        name = args[1]
        module = importlib.import_module(name + ".__main__" if importlib.util.find_spec(name).submodule_search_locations else name)
        return module.main, args[2:]
    path = ROOT / args[0]
    assert path.is_file(), f"README names {args[0]}, which does not exist"
    name = f"readme_{path.stem}"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module.main, args[1:]


def make_targets() -> set[str]:
    return set(re.findall(r"^([A-Za-z0-9_./-]+):", (ROOT / "Makefile").read_text(), flags=re.MULTILINE))


def test_the_extractors_find_the_readme_s_blocks_and_commands():
    blocks = python_blocks()
    assert any("inverse_dynamics" in b for b in blocks) and len(blocks) >= 5
    commands = command_lines()
    assert "make test-fast" in commands and any(c.startswith("python -m hcdrnn.data generate") for c in commands)
    sample = "x\n```bash\npython train.py --a 1 \\\n    [--b N] # note\nls\n```\nthen `python evaluate.py --c a|b ...` and `pip x`\n"
    assert command_lines(sample) == ["python train.py --a 1 [--b N]", "python evaluate.py --c a|b ..."]
    assert _tokens("python evaluate.py [--max-concurrent N] [--backend local|ray] [--only a ...]") == [
        "python", "evaluate.py", "--max-concurrent", "2", "--backend", "local", "--only", "a"]


@pytest.mark.parametrize("line", sorted(set(command_lines())))
def test_readme_command_line_names_an_existing_target_script_and_options(line, monkeypatch):
    words = _tokens(line)
    if words[0] == "make":
        missing = set(words[1:]) - make_targets()
        assert not missing, f"{line!r}: no Makefile target {sorted(missing)}"
        return
    for word in words:
        if word.startswith("configs/"):
            assert (ROOT / word).exists(), f"{line!r}: {word} does not exist"
    monkeypatch.chdir(ROOT)
    main, argv = _script_main(words[1:])
    if not argv and line in inline_commands():
        return  # prose naming a command (`python -m hcdrnn.data`), not a command line: it exists
    _parse_only(main, argv, monkeypatch)


def test_the_command_check_catches_a_wrong_option(monkeypatch):
    main, argv = _script_main(["train.py", "--no-such-option"])
    with pytest.raises(pytest.fail.Exception, match="refused"):
        _parse_only(main, argv, monkeypatch)
    assert "no-such-target" not in make_targets()


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory) -> Path:
    from hcdrnn.data import GeneratorConfig, generate_dataset, save_dataset

    path = tmp_path_factory.mktemp("readme") / "tiny.h5"
    cfg = GeneratorConfig(trajectories=2, duration=0.5, paper_paths=False)
    save_dataset(generate_dataset(None, cfg, progress=False), path)
    return path


@pytest.mark.slow
def test_every_readme_python_block_runs(tiny_dataset, tmp_path, fork_python):
    """All blocks side by side, each in its own process (``fork_python``: forked with torch imported,
    with the Agg backend of matplotlib): exit status 0."""
    procs = {}
    for i, block in enumerate(python_blocks()):
        code = block.replace("data/stewart.h5", str(tiny_dataset))
        procs[i] = fork_python.start(code, tmp_path / f"block{i}.log", {"MPLBACKEND": "Agg"})
    failed = []
    for i, proc in procs.items():
        status = fork_python.wait(proc, timeout=600)
        if status != 0:
            out = (tmp_path / f"block{i}.log").read_text()
            failed.append(f"README block {i}:\n{python_blocks()[i]}\n--- exit {status}:\n{out[-3000:]}")
    assert not failed, "\n\n".join(failed)
