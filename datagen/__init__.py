"""Data generation: synthetic scenes (``vipose-synth``), trajectories, IMU synthesis,
and loading recordings as sequences for training and evaluation.

On top of the vision core (rendering, meshes), the object catalogue and the
recording format (vipose.replay); the service never imports it."""
