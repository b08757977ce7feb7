"""System identification of the Dual Smart Drive from CSV logs."""
