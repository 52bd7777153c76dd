"""Evaluating trackers on recordings (``vipose-eval``): metrics, the evaluator, plots.

On top of the vision core and of data generation (vipose.datagen: synthetic
scenes, recordings loaded as sequences); the service never imports it."""
