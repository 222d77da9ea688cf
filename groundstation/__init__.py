"""Ground station: live monitoring, operator commands, tlog recording and post-flight reports."""
