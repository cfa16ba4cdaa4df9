"""hdlrm.runtime."""
