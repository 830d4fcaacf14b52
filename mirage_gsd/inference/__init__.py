"""From a trained model to depth maps: the one checkpoint-to-module loader (:mod:`.checkpoint`),
the Python API (:mod:`.api`) and merged exports in the backbone's own library format with a model
card (:mod:`.export`). ``predict``'s writer is a callback
(:mod:`mirage_gsd.callbacks.predict_writer`)."""
