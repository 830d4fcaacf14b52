"""From a trained model to depth maps: the Python API (:mod:`.api`), merged exports in the
backbone's own library format with a model card (:mod:`.export`) and ``predict``'s writer."""
