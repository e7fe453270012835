"""Output: figures, records (atomic result folders, gains and spec files) and study writers."""

from .montecarlo import fault_penalty_rows, flight_array, flight_arrays, flight_key
from .records import (jsonable, load_gains, load_scenario_file, load_spec, prepare_output, pytree_to_dict, result_folder, run_metadata,
                      save_gains, with_provenance, write_json, write_npz_atomic, write_text_atomic)

__all__ = ["fault_penalty_rows", "flight_array", "flight_arrays", "flight_key", "jsonable", "load_gains", "load_scenario_file", "load_spec", "prepare_output", "pytree_to_dict", "result_folder",
           "run_metadata", "save_gains", "with_provenance", "write_json", "write_npz_atomic", "write_text_atomic"]
