"""Runs that compose the packages below, one subpackage per kind: ``lightning``, the LightningCLI of
``fit`` / ``validate`` / ``test`` / ``predict`` (GSD or the mirage mask, chosen by the config's model
class); ``studies``, the comparisons that run it many times and tabulate (the world study, the mask
study, the gate chosen for a student, the mask designs, their worker processes); ``pipelines``, the
end-to-end recipes (the quickstart demo, the world teacher's training). Imports run studies ->
pipelines -> lightning; their place among the layers is in docs/design.md."""
