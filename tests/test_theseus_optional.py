"""theseus-ai is optional: without it ``import bilevel`` (and ``blct``) still works, and
asking for the theseus backend fails early with the install command. Runs whether theseus
is installed or not (its absence is simulated)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
# Make `import theseus` fail the way it does when the package is not installed.
HIDE = "import sys; sys.modules['theseus'] = None; "


def run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", HIDE + code], capture_output=True, text=True,
                          timeout=300, cwd=ROOT)


def test_missing_theseus_gives_the_install_command(monkeypatch):
    import bilevel
    from bilevel.nls import theseus_costs, theseus_extra

    monkeypatch.setitem(sys.modules, "theseus", None)
    theseus_costs._theseus_classes.cache_clear()
    try:
        assert not theseus_extra.theseus_available()
        with pytest.raises(ImportError, match="scripts/install_theseus.sh") as err:
            bilevel.NLSLayer()
        assert isinstance(err.value, bilevel.TheseusNotInstalled)
        assert "theseus-ai" in str(err.value)
    finally:  # monkeypatch puts the real module back; drop the cached failure
        theseus_costs._theseus_classes.cache_clear()


def test_packages_import_without_theseus():
    res = run("import bilevel, blct, blct.lower.nls, blct.experiments.train; "
              "from bilevel import NLSProblem, QP; import torch; "
              "p = NLSProblem.from_qp(QP(torch.eye(2), torch.zeros(2), torch.eye(2), "
              "torch.ones(2))); print('ok', p.n)")
    assert res.returncode == 0, res.stderr[-2000:]
    assert "ok 2" in res.stdout


def test_lower_nls_without_theseus_fails_before_training(tmp_path):
    code = ("import runpy; sys.argv = ['dqct.py', '+scenario=left', 'lower=nls', "
            f"'hydra.run.dir={tmp_path}']; "
            "runpy.run_path('examples/dqct.py', run_name='__main__')")
    res = run(code)
    assert res.returncode == 2, (res.returncode, res.stderr[-2000:])
    assert "install_theseus.sh" in res.stderr
    assert not (tmp_path / "checkpoints").exists()
