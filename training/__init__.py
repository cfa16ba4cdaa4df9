"""hdlrm.training."""
