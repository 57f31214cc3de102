"""Pieces shared by GraphPoint and the baselines (language encoder, normalisation, ...)."""
