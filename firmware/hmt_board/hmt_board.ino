// Arduino IDE wrapper for the hmt board firmware (the source of truth is ../src, built without the
// IDE by firmware/Makefile). `make ide` copies ../src/hmt_board.c and ../src/protocol.h into this
// folder; then open this sketch, pick "Arduino Mega or Mega 2560" and Upload. The IDE compiles the
// .c file as C; it defines main() itself, so the Arduino core's setup()/loop()/millis() are not used
// (and must not be: the firmware owns Timer0, Timer1, Timer4, Timer5 and USART0).
