"""Post-flight analysis of run logs: metrics, report (terminal, JSON, HTML) and the paper-style plots."""
