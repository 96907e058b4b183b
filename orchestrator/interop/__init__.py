"""Other tools' formats and importers: SSP export and its verification, libcosim.

Imports every layer below it.
"""
