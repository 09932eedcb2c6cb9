"""The model lab: measurement files, replay of the model against them, comparison, effect fitting, diagnosis,
the model ledger, excitation design and synthetic measurements."""
