"""Evaluation and analysis: metric plugins, ``n2n eval``, attention maps, plots, ``n2n compare``.

Kept import-light: the registry imports ``n2n.analysis.metrics`` (numpy only) at discovery.

    metrics      ADE / FDE / AOE / collision functions and plugins, per-scenario aggregation
    evaluate     evaluate(student, cfg, dataset, ...) -> metrics.json, predictions .npz round trip
    attention    Grad-CAM / activation maps of the vision encoder's last layer (Figure 4)
    plots        camera projection, top-down trajectory plots, bar charts, training curves
    compare      results of runs and sweeps -> the Table 1 layout (mean +- std over seeds)
    report       the self-contained HTML report
    commands     `n2n eval`, `n2n attention`, `n2n compare`
"""
