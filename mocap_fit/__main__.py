"""`python -m mocap_fit` runs the command-line interface."""

from mocap_fit.cli import run

if __name__ == "__main__":
    run()
