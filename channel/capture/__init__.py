"""Packet capture of the experiment network: what each captured robot sent, before any
shaping, and what was delivered to it, after (docs/capture.md)."""
