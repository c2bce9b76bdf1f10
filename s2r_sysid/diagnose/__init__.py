"""Compare models with rig logs and diagnose which unmodelled effect causes the gap."""
