"""The run machinery: the stage runner and its ledger."""
