"""Evaluating trackers on recordings (``vipose-eval``): metrics, the evaluator, plots.

On top of the vision core and the recordings package (vipose.replay); the
service never imports it."""
