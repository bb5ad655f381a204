"""`python -m bevkit ...` is the `bevkit` command (what `torchrun -m bevkit train ...` runs)."""
from bevkit.cli import entry

if __name__ == "__main__":
    entry()
