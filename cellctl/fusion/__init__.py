"""Multimodal fusion: the recognition window (time manager) and the fused-command classifier.

Modules: ``grammar`` (the command table), ``time_manager`` (windows and their tensor),
``decision`` (the grammar/classifier rule and clarifications), ``duration`` (WAIT_TIME text),
``service`` (FusionService), ``model`` / ``train`` / ``dataset`` (torch: the MLP), ``cli``, ``bench``.
Importing this package imports nothing heavy; torch comes in only with ``model`` and ``train``.
"""
