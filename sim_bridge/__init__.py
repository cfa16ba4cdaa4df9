"""hdlrm.sim_bridge."""
