"""``pipeline bench accuracy | ablation | speed``: the paper's tables on our data, as JSON + markdown + PNG.

Each bench variant is a workspace ``<out>/<suite>/<variant>/`` (default ``artifacts/bench/``) in which the stages
run directly (the code `pipeline run` calls, without DVC), with ``--set``-style overrides over a preset chosen by
``--budget``; finished stages are shared between variants (``pipeline.bench.chain``). Modules: ``budgets`` (run
sizes), ``chain`` (variant workspaces), one module per suite (``accuracy``, ``ablation``, ``speed``), ``report``
(machine, tables, files) and ``commands`` (the CLI). Results: ``<out>/<suite>.json`` (every row, the budget, the
machine, the command), ``<out>/<suite>.md`` (markdown tables) and ``<out>/<suite>.png``.
"""

from pipeline.bench.commands import app

__all__ = ["app"]
