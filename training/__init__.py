"""Training VIPose (``vipose-train``): pair samplers, the training loop, IMU pre-training.

On top of the vision core and of data generation (vipose.datagen: synthetic
scenes, recordings loaded as sequences); the service never imports it."""
