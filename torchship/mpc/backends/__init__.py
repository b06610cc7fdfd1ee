"""QP backends of the SQP subproblem."""
