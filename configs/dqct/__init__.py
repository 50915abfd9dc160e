"""The Hydra configuration of ``examples/dqct.py``, importable as the package ``blct.conf``
(``blct/conf`` is a link to this folder, so a checkout, a worktree on ``PYTHONPATH``, an
editable install and the wheel all read the same files)."""
