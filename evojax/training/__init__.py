"""Progressive-alignment training: freezing tables, optimizer, sharded train step,
checkpoints, loop."""
