"""``controller hmi passwd FILE USER``: add a user to the HMI's users file, or give
one a new password (read twice from the terminal, or once from stdin when it is not
a terminal). Only the salted scrypt hash is written."""

from __future__ import annotations

import argparse
import getpass
import sys

from controller.hmi.users import UsersFileError, set_password


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", help="the users file (hmi.users_file of the cell file)")
    parser.add_argument("user", help="the user's name (1-32 letters, digits, _ . -)")


def run(args: argparse.Namespace) -> int:
    if sys.stdin.isatty():
        password = getpass.getpass(f"password for {args.user}: ")
        if getpass.getpass("again: ") != password:
            print("controller hmi passwd: the passwords differ", file=sys.stderr)
            return 1
    else:
        password = sys.stdin.readline().rstrip("\n")
    try:
        set_password(args.file, args.user, password)
    except (UsersFileError, ValueError, OSError) as exc:
        print(f"controller hmi passwd: {exc}", file=sys.stderr)
        return 1
    print(f"{args.file}: {args.user} set")
    return 0
