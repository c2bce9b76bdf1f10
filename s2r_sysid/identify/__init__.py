"""Identification: windows from logs, CasADi (IPOPT) and scipy fitters, identifiability."""
