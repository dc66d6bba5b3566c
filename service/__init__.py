"""HTTP API of treecore (FastAPI): uploads, job status, bundle downloads, previews.

It enqueues work by task name through ``worker.pipeline`` and never imports ``worker.tasks``.
"""
