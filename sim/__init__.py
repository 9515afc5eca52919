"""MuJoCo stand-in for the AUBO-i5 unplug-transfer-insert cell."""
