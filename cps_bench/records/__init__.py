"""Files, processes and records: atomic writes, CSV tables, the checks of the output
folder, the error lines of faults, process identity and CPU, job states and the MLflow
tracking store. The lowest layer: it imports nothing else of the project.
"""
