"""The safety layer between the chain and the bus (issue #4): pure blocks, no I/O.

flags      the limit and fault bits every block reports with
"""
