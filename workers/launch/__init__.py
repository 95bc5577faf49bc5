"""Starting and watching the processes of a run: the local supervisor behind ``pi-a3c train``
(`supervisor`), the Ray launcher (`ray_launcher`), the evaluator process (`eval_loop`), and
the process helpers they share (`processes`)."""
