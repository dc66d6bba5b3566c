"""Celery adapter of treecore: the app, its settings, one thin task per pipeline stage.

``worker.app``, ``worker.settings``, ``worker.jobs`` and ``worker.pipeline`` hold no pipeline
code, so the service imports them; only ``worker.tasks`` (loaded by the worker) runs stages.
"""
