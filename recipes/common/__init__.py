"""Helpers every recipe's ``main.py`` uses: command-line bootstrap, config checks, stage runners.

Shared *builders* live in the package (:mod:`recipes.common.builders`); this folder only holds
glue that is specific to the recipe command lines.
"""
