"""The lab: studies, sweeps, the results ledger, statistics, figures and diagnostics."""
