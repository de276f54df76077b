"""nbvh.server: the compression service. ``core`` holds the job operations behind both faces (``grpc_api``,
``rest_api``; ``app`` serves them, ``cli`` is ``nbvh-server``); ``auth`` the tenants' tokens; ``transitions`` the
job state machine and ``apply_run_event``; ``events`` and ``followers`` the event hub and identical in-flight jobs;
``reports`` and ``metrics`` what a job and the service report; ``config`` every setting; ``demo`` the main job end
to end. ``store`` keeps the state (jobs, blobs), ``dispatch`` runs the jobs (here, or on distributed workers)."""
