"""runespace: what every space (Map Manager, robot) shares.

Message schemas (Tables 5.1–5.4 of the thesis), the barrier client that a space uses to arrive at
step k and learn the emulated time, and the JSON-lines logging of a space. Each idea is defined here
once; the images import it rather than carry copies.
"""
