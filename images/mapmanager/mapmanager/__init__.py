"""mapmanager: the Map Manager space, ground truth of the emulated world.

It emulates every robot's hardware (GPS, visual sensor, WLAN card sensing), moves robots along the
trajectories they report, detects obstacles, neighbourhoods and collisions, and reports positions to
the master every step.
"""
