"""Trainers built on torchship (Q-learning over missions); torchship never imports this."""
