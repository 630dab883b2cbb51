"""CiA 402 servo drives and CiA 406 encoders over CANopen, with the `canopen` library."""
