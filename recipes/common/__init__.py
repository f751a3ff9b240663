"""Glue every recipe's ``main.py`` shares; the package (``jopat_rl``) never imports it.

* :mod:`.cli`           the command line: Hydra, ``--smoke``, one-screen config errors;
* :mod:`.recipe_config` and :mod:`.checks`: every config check, before any long work starts;
* :mod:`.builders`      ``make_*`` builders: data, model, evaluation envs, policy;
* :mod:`.stages`        the parts a recipe's ``main.py`` builds (logger, model, loss, sampler, training config)
  and the stages they chain: pretraining, finetuning, evaluation, report;
* :mod:`.run_dir`       the run directory;
* :mod:`.report`        run-directory artefacts: metrics.json, plots, tables, track overlay, video.

The config blocks the recipes share are Hydra groups in ``recipes/conf``.
"""
