"""The vehicle link: MAVLink over UDP, TCP or serial, through pymavlink's codec."""
