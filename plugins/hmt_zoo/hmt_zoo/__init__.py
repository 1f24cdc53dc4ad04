"""hmt_zoo: the networks and driving tasks of Solomon & Charette, shipped as an ordinary hmt plugin."""
