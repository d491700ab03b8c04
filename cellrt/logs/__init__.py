"""The job log: the recorder that writes it, the streaming reader that checks it, and what is read
from it (the job as logged, the audit, the report, replay, the training set, the Foxglove view)."""
