"""`python -m hmt_core.summary model=NAME`: the layer table of a model built from its YAML.

Columns: layer, op, input(s), output shape (per frame `xT` when the layer runs on every frame of the
window), parameters, multiply-accumulates (per frame for per-frame layers). Totals: parameters,
MACs of one live step (past frames' features cached) and of one window computed from scratch.
`python -m hmt_core.summary all=true` prints one line per registered model config (the README table).
"""
from __future__ import annotations

from hmt_core.errors import HmtError

from .builder import GraphModel, build_model, list_models


def _fmt(n: int) -> str:
    return f"{n:,}"


def summary_table(model: GraphModel) -> str:
    rows = [("layer", "op", "from", "output", "params", "MACs")]
    for lay in model.layers:
        out = str(lay.info) + (f" (x{model.history})" if lay.info.seq and model.history > 1 else "")
        rows.append((lay.name, lay.op_name, ",".join(lay.inputs), out, _fmt(lay.params), _fmt(lay.macs)))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = [f"model {model.name} ({model.role}) from {model.source}",
             f"input {'x'.join(map(str, model.input_shape))}, history {model.history} frame(s)"]
    for j, r in enumerate(rows):
        lines.append("  ".join(c.rjust(w) if i >= 4 else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths))))
        if j == 0:
            lines.append("  ".join("-" * w for w in widths))
    lines.append(f"total parameters: {_fmt(model.n_params)}")
    lines.append(f"MACs per live step (past frames cached): {_fmt(model.step_macs())}")
    lines.append(f"MACs per window from scratch ({model.history} frame(s)): {_fmt(model.window_macs())}")
    return "\n".join(lines)


def zoo_table(names: list[str] | None = None) -> str:
    """Markdown table of every model config on the search path (or `names`)."""
    if names is None:
        names = list_models()
    lines = ["| model | role | input | history | parameters | MACs / step | MACs / window |",
             "|---|---|---|---:|---:|---:|---:|"]
    for n in names:
        m = build_model(n)
        lines.append(f"| {n} | {m.role} | {'x'.join(map(str, m.input_shape))} | {m.history} | {_fmt(m.n_params)} "
                     f"| {_fmt(m.step_macs())} | {_fmt(m.window_macs())} |")
    return "\n".join(lines)


BEGIN, END = "<!-- zoo-table: python -m hmt_core.summary all=true readme=README.md -->", "<!-- /zoo-table -->"


def update_readme(path: str, table: str) -> None:
    """Replace the text between the zoo-table markers of a README with `table`."""
    from pathlib import Path


    p = Path(path)
    text = p.read_text()
    if BEGIN not in text or END not in text:
        raise HmtError(f"no zoo-table markers ({BEGIN} ... {END})", path=p)
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    p.write_text(f"{head}{BEGIN}\n{table}\n{END}{tail}")
