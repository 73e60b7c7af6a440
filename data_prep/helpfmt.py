"""--help with the defaults (issue 22), for every command of the project (data_prep is the
package every stage may import): argparse's ArgumentDefaultsHelpFormatter, minus the noise
of "(default: None)" on required options and "(default: False)" on plain flags."""
from __future__ import annotations

import argparse


class DefaultsHelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    def _get_help_string(self, action: argparse.Action) -> str:
        if action.required or action.default in (None, False) or isinstance(
                action, (argparse._StoreTrueAction, argparse._StoreConstAction)):
            return action.help or ""
        return super()._get_help_string(action)
