#!/usr/bin/env python3
"""Read candump log files with python-can's own reader (can.io.CanutilsLogReader): a parser
tandem does not contain.

For each FILE it prints one JSON object per frame on stdout, in file order: the timestamp in
microseconds (as the log wrote it: python-can gives seconds as a float, rounded back here), the
channel, the arbitration id, the extended / remote / error flags, the DLC and the data as hex.
A file the reader refuses gives {"file": ..., "error": "..."} and the script exits 1.
"""
import json
import sys

from can.io.canutils import CanutilsLogReader


def main(paths):
    status = 0
    for path in paths:
        try:
            for msg in CanutilsLogReader(path):
                print(json.dumps({
                    "t_us": round(msg.timestamp * 1e6),
                    "channel": msg.channel,
                    "id": msg.arbitration_id,
                    "extended": msg.is_extended_id,
                    "remote": msg.is_remote_frame,
                    "error": msg.is_error_frame,
                    "dlc": msg.dlc,
                    "data": bytes(msg.data).hex(),
                }))
        except Exception as e:  # the test reports any refusal as a failure, with its words
            print(json.dumps({"file": path, "error": f"{type(e).__name__}: {e}"}))
            status = 1
    return status


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
