"""A run without MAVLink (floor 1 of docs/INTERFACES.md): the scenario loader (``scenario``), the
direct loop (``direct``: FMU and controller in one process), the results recorder and the one
trajectory reader (``results``), the one strict-JSON writer (``jsonio``) and the paper's figures
(``plots``). Imports fmu_plant and controller only."""
