"""Policies as the evaluator and the servers see them: PolicyIO (inputs and outputs as data), the
EvalPolicy protocol, its adapters and make_policy."""
