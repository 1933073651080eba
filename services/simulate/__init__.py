"""Simulated participants: a pure participant model and a driver through the real study stack."""
