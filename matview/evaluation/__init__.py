"""Evaluation like the paper (DESIGN §6): `evaluate` (the metrics, the run over a folder of
reference materials, the report and its Markdown table; `matview eval`) and `figures` (its
bar chart and comparison grids)."""
