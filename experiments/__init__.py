"""Studies built on training: the resumable experiment runner over TOML specs (`runner`; the
specs are the ``*.toml`` files beside this package), learning curves and summaries
(`results`, `summary`, `plots`), the demonstrator diagnosis behind ``pi-a3c analyze
planner`` (`diagnose`), and the progress bar of long jobs (`progress`)."""
