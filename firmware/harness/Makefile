# Builds the simavr harness that runs the real firmware with its UART on a pty.
# Needs: apt install simavr libsimavr-dev libsimavrparts1 libelf-dev
BUILD ?= ../build
CFLAGS ?= -O2 -g
CFLAGS += -std=gnu11 -Wall -Wextra -Werror -I/usr/include/simavr -I/usr/include/simavr/parts
LDLIBS = -lsimavrparts -lsimavr -lelf -lpthread -lutil

$(BUILD)/triscan-simavr: harness.c | $(BUILD)
	$(CC) $(CFLAGS) -o $@ $< $(LDLIBS)

$(BUILD):
	mkdir -p $@

clean:
	rm -f $(BUILD)/triscan-simavr

.PHONY: clean
