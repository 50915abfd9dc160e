"""The Hydra configuration of ``examples/acrl.py``, importable as the package ``acrl.conf``
(``acrl/conf`` is a link to this folder)."""
