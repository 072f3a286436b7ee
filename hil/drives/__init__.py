"""Emulated CiA 402 drives with motor and encoder, and their fault injection."""
