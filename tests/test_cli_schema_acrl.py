"""``examples/acrl.py``'s command-line schema, property-based (issue 28; the dqct half and
the strategies are tests/test_cli_schema.py): every key of the composed ``acrl``
configuration given its default is accepted by the check :func:`acrl.train.run` makes
before writing anything, and given a value of the wrong type (or a float that is not
finite) refused with a ValueError naming the key — exit 2 in ``examples/acrl.py``."""

from __future__ import annotations

from typing import Any

import pytest

pytest.importorskip("hypothesis")
from hypothesis import given  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

import acrl.train  # noqa: E402
from tests.test_cli_schema import leaves, wrong_values  # noqa: E402

check_config = getattr(acrl.train, "check_config", None)
pytestmark = pytest.mark.skipif(
    check_config is None, reason="acrl.train.check_config (issue 28 row 8, helper h5's "
    "branch) is what examples/acrl.py validates with; absent until that branch lands")

#: Keys read only for display or by the per-action benchmark's solver (any value runs).
UNCHECKED = ("progress", "eval.cvxpy_solver", "task.name")


def acrl_config(overrides: list[str]) -> dict[str, Any]:
    from hydra import compose, initialize_config_module
    from omegaconf import OmegaConf

    with initialize_config_module("acrl.conf", version_base=None):
        cfg = compose("acrl", overrides=overrides)
    plain: dict[str, Any] = OmegaConf.to_container(cfg, resolve=True)  # type: ignore[assignment]
    plain.pop("hydra", None)
    return plain


SCHEMA = {k: v for k, v in leaves(acrl_config([])).items() if k not in UNCHECKED}


def set_key(cfg: dict[str, Any], key: str, value: Any) -> None:
    *parents, last = key.split(".")
    for part in parents:
        cfg = cfg[part]
    cfg[last] = value


@given(st.data())
def test_every_acrl_setting_is_checked_by_name(data):
    cfg = acrl_config([])
    keys = data.draw(st.lists(st.sampled_from(sorted(SCHEMA)), min_size=1, max_size=3,
                              unique=True))
    invalid = []
    for key in keys:
        if data.draw(st.booleans()):
            set_key(cfg, key, SCHEMA[key])
        else:
            set_key(cfg, key, data.draw(st.sampled_from(wrong_values(SCHEMA[key]))))
            invalid.append(key)
    assert check_config is not None
    if not invalid:
        check_config(cfg)
        return
    with pytest.raises(ValueError) as err:
        check_config(cfg)
    assert any(k.rsplit(".", 1)[-1] in str(err.value) for k in invalid), (keys, err.value)
