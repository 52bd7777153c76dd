"""Offline tools on recordings (training, evaluation). They sit on top of both the
vision core and the recordings package (vipose.replay); nothing else imports them."""
