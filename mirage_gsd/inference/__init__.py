"""From a trained model to depth maps: the one checkpoint-to-module loader (:mod:`.checkpoint`),
the Python API (:mod:`.api`) and merged exports in the backbone's own library format with a model
card (:mod:`.export`), and the files ``predict`` writes for each photo (:mod:`.prediction_files`,
which ``predict``'s writer, the callback :mod:`mirage_gsd.callbacks.predict_writer`, calls)."""
