"""`python -m mocap_fit` runs the command-line interface."""

from mocap_fit.cli import main

if __name__ == "__main__":
    main()
