"""The mirage mask: a small network that says, per pixel, where a depth model is likely fooled by
paint, and the gate that lets the GSD student answer only there.

``network`` holds the mask network and its gate settings (what a mask checkpoint or export stores),
``gate`` the gated depth network (teacher outside the mask, student inside, one backbone),
``data`` the mask's training and evaluation data (ROI labels; twins, flat renders and negatives
all 0) and ``module`` the Lightning task that trains it and chooses the gate on validation scenes;
``people`` measures a GSD module's students and mask on held-out photos of real people.
``gate`` and ``module`` import ``network``; ``data`` imports neither (the module only consumes its batches),
``people`` only ``data``.
"""
