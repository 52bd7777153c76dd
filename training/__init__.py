"""Training VIPose (``vipose-train``): pair samplers, the training loop, IMU pre-training.

On top of the vision core and the recordings package (vipose.replay); the
service never imports it."""
