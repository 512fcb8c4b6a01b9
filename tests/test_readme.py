"""The README is the manual: its commands are CI's, and its code blocks run."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def code_blocks(lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", README, flags=re.S)


def test_exactly_two_setup_commands_and_ci_runs_the_test_one():
    bash = [b.strip() for b in code_blocks("bash")]
    assert len(bash) == 2, "the README has exactly two set-up commands"
    main_cmd, test_cmd = bash
    assert main_cmd.startswith("pip install") and "sltd reproduce --env synthetic" in main_cmd
    assert "pytest" in test_cmd
    assert test_cmd.index("torch==2.13.0") < test_cmd.index(".[test]"), "pin torch before the SB3 extra"
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert test_cmd in ci, ".ci/run must run the README's test command verbatim"


def test_python_blocks_run(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    blocks = code_blocks("python")
    assert blocks
    for block in blocks:
        code = block.replace("/tmp/", f"{tmp_path}/")
        exec(compile(code, "README.md", "exec"), {"__name__": "__readme__"})
    assert capsys.readouterr().out


def test_the_minari_snippet_runs_twice_without_warnings(tmp_path, monkeypatch):
    """A user re-running the README's Minari block must not hit "already exists" or any warning."""
    import warnings

    import pytest

    pytest.importorskip("minari")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    (block,) = [b for b in code_blocks("python") if "to_minari" in b]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        # The README's own snippet makes sltd/Synthetic-v0; beside v1, Gymnasium calls it "out of date".
        import sltd_envs

        warnings.filterwarnings("ignore", message=sltd_envs.V0_NOT_OUT_OF_DATE, category=DeprecationWarning)
        for _ in range(2):
            exec(compile(block.replace("/tmp/", f"{tmp_path}/"), "README.md", "exec"), {"__name__": "__readme__"})
