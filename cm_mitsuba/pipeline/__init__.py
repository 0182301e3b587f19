"""The whole edit: one run (run) and many (batch). Imports every stage."""
