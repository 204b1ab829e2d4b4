"""Selective scan (Mamba S6): the linear group RNN operator."""
