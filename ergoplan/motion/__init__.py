"""Motion models: next positions of the team from the ledger, |step| ≤ v_max."""
