"""morphsurf's orchestrator, in folders by role, each with its rule at the top of its
``__init__``: ``cosim`` (the engine) and ``design`` (pure control design) at the bottom, then
``scenarios``, then ``sweeps``, ``ssp``, ``hil`` and ``validation`` side by side, ``cli`` on top
(docs/layout.md). The import-linter contracts in pyproject.toml hold the arrows.
"""
