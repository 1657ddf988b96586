"""The websocket close codes the console sends (RFC 6455 and its registry), declared
once."""

CLOSE_NORMAL = 1000
# The message's type is not one this socket takes (text where binary is expected).
CLOSE_UNSUPPORTED_DATA = 1003
# A refused upgrade or message (also when the server cannot send an HTTP answer).
CLOSE_POLICY_VIOLATION = 1008
CLOSE_MESSAGE_TOO_BIG = 1009
CLOSE_SERVER_ERROR = 1011
# Every connection slot is taken (`ConnectionSlots`).
CLOSE_TRY_AGAIN_LATER = 1013
