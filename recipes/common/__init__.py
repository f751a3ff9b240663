"""Helpers every recipe's ``main.py`` uses: command-line bootstrap, config checks, stage runners.

Shared *builders* live in the package (:mod:`jopat_rl.training.builders`); this folder only holds
glue that is specific to the recipe command lines.
"""
