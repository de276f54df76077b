"""nbvh.server.dispatch: runs queued jobs. ``local`` runs each job in a worker process on this machine."""
