"""The sim-to-real gap diagnosis (docs/gap.md): `tcdiag gap diagnose` and `tcdiag gap validate`."""
