"""``s2r-sysid loop``: record, fit and diagnose, check feasibility, train, deploy, until the
policy holds the rig or the loop can say why none can (``s2r_sysid.loop.run``)."""
