/* The board protocol, version 2 (docs/protocol.md; the host's twin is hmt_core/drive/protocol.py).
 * A packet is COBS(type | seq u16 | payload | crc16) followed by 0x00; all fields little-endian;
 * crc16 is CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF) over type, seq and payload. */
#ifndef HMT_PROTOCOL_H
#define HMT_PROTOCOL_H

#ifndef PROTOCOL_VERSION
#define PROTOCOL_VERSION 2 /* 2: STATUS carries rc_intent_us (the intent channel, D3) */
#endif
#define FW_MAJOR 1
#define FW_MINOR 1 /* 1.1: the intent channel (D3) */
#define FW_PATCH 0
#ifndef BOARD_ID
#define BOARD_ID 1UL
#endif

#define MAX_PACKET 48

/* host -> board */
#define PKT_HELLO 0x01        /* u8 version, u16 throttle neutral us, u16 steering centre us */
#define PKT_COMMAND 0x02      /* u8 mode, u8 flags, u16 steering us, u16 throttle us */
#define PKT_MODE_REQUEST 0x03 /* u8 mode */
#define PKT_HEARTBEAT 0x04    /* (empty) */
/* board -> host */
#define PKT_BOOT 0x80         /* as HELLO_ACK, sent once after every reset */
#define PKT_HELLO_ACK 0x81    /* u8 version, u8 fw major, minor, patch, u32 board id, u8 mode, u8 reset cause */
#define PKT_STATUS 0x82       /* see docs/protocol.md, every 20 ms */
#define PKT_MODE_ACK 0x83     /* u8 mode now, u8 requested, u8 accepted, u8 reason, u16 request seq */

#define MODE_MANUAL 0
#define MODE_RECORDING 1
#define MODE_AUTONOMOUS 2

#define FLAG_FAILSAFE 0x01
#define FLAG_RC_OVERRIDE 0x02
#define FLAG_RC_LOST 0x04
#define FLAG_HOST_SILENT 0x08
#define FLAG_NO_SESSION 0x10
#define FLAG_WATCHDOG_RESET 0x20

#define REASON_OK 0
#define REASON_RC_THROTTLE 1
#define REASON_RC_LOST 2
#define REASON_NO_SESSION 3
#define REASON_BAD_MODE 4

/* timing and limits */
#define COMMAND_TIMEOUT_US 250000UL /* autonomous: no valid COMMAND for this long -> neutral throttle */
#define RC_TIMEOUT_US 100000UL      /* no receiver pulse for this long -> receiver lost */
#define HOST_SILENT_US 500000UL
#define STATUS_PERIOD_US 20000UL
#define OVERRIDE_US 100             /* transmitter throttle this far off neutral overrides the host */
#define PULSE_MIN_US 800
#define PULSE_MAX_US 2200
#define DEFAULT_NEUTRAL_US 1500
#define DEFAULT_CENTER_US 1500

#endif
