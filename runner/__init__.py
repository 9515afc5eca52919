"""The trial runner: pending slots of a locked schedule -> rollouts (sim or real) -> ledger."""
