"""Hardware-in-the-loop rehearsal (docs/hil.md): ``config`` (options, faults, link budget),
``impair`` (link impairment), ``budget`` (bytes per message x rate against the line),
``rehearsal`` (``run_hil``), ``report`` (hil_report.json, checks, plot). ``helivs hil`` is its
command line."""
