"""The LightningCLI of ``fit`` / ``validate`` / ``test`` / ``predict``: the CLI and its hooks (``cli``), the
two tasks chosen by the config's model and data classes (``tasks``), the parsers and their one-line
errors (``parsing``), Lightning's restore through the checked reader (``restore``) and the run
folder's rules (``run_folder``)."""
