"""MuJoCo (robosuite) tasks, scripted experts, a teleop-like recorder, perturbations and the closed-loop evaluator."""
