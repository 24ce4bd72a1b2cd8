"""Importers: runs of other codebases (the reference X-IL code) -> this project's checkpoint
format. Nothing here executes a pickle (:mod:`xil_server.importers.safe_pickle`)."""
