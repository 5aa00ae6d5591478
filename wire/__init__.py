"""wire: what every falconet process shares — key expressions, versioned msgpack codecs, session opening
from CLI flags, liveliness helpers. Imports nothing else of falconet's."""

from wire.codec import (CONTROL_COMMANDS, PROTOCOL_VERSION, Act, Control, ErrorReply, Info, Learn, Obs,
                        PredictReply, PredictRequest, Stats, TrialRecord, WireError, payload_bytes, peek_kind)
from wire.keys import PREFIX, Keys, check_name
from wire.liveliness import Membership, wait_for_tokens
from wire.session import (DEFAULT_ENDPOINT, StopFlag, add_zenoh_args, callback, config_from_args,
                          configure_runtime, install_signal_handlers, make_config, open_session, run_process,
                          setup_logging, watch_parent)

__all__ = ["CONTROL_COMMANDS", "PROTOCOL_VERSION", "Act", "Control", "ErrorReply", "Info", "Learn", "Obs",
           "PredictReply", "PredictRequest", "Stats", "TrialRecord", "WireError", "payload_bytes", "peek_kind",
           "PREFIX", "Keys", "check_name", "Membership", "wait_for_tokens", "DEFAULT_ENDPOINT", "StopFlag",
           "add_zenoh_args", "callback", "config_from_args", "configure_runtime", "install_signal_handlers",
           "make_config", "open_session", "run_process", "setup_logging", "watch_parent"]
