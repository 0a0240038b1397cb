"""Classical baselines that run beside DVLO on the same scans."""
