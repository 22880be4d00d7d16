"""Project tools run by make (lint checks)."""
