"""The scorecard: every controller on every scenario and robustness variant, judged against written thresholds."""
