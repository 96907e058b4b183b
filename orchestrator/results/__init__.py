"""What is read back from run folders: the summary (a function of the folders), figures and reports.

Imports store, spec, engine (types only) and fmus.
"""
