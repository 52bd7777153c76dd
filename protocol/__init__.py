"""Wire contract of vipose: keys, messages, codec, validation. numpy + msgpack only."""
