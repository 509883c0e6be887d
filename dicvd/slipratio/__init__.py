"""Tyre longitudinal slip ratio at the contact patch (thesis chapter 6).

Pure algorithms (no Prefect, no store paths), one topic per module; the stages are in
:mod:`tasks.slipratio`.
"""
