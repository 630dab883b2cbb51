"""The two CAN nodes on one skeleton (common.py: heartbeat, send budget, frame tap, stop
flag, summaries): the controller process (controller.py) and the plant emulator (plant.py).
Both speak to the actuator through a drive (hil.drives)."""
