# Build the example C clients against a generated library.
#
#   python build.py --out build/contirobot      # from the project root
#   make -C codegen/examples BUILD=$(realpath build/contirobot)
#   LD_LIBRARY_PATH=build/contirobot/lib codegen/examples/forward_dynamics_demo
#   codegen/examples/closed_loop_demo           # experiment B, 20 s, via contirobot_loop_step
#   codegen/examples/loop_threads 4 2000        # the step from 4 threads, checked bitwise
#
# closed_loop_demo and loop_threads need the library's closed loop (build.py's
# default, impedance_force on experiment B; any force controller for loop_threads).
#
# BUILD is the folder build.py wrote (include/, lib/, src/).  The rpath makes
# the binary find the library without LD_LIBRARY_PATH.
BUILD ?= ../../build/contirobot
CC ?= cc
CFLAGS ?= -O2 -Wall -Wextra -Werror -std=c99 -D_POSIX_C_SOURCE=199309L
LDFLAGS ?=

all: forward_dynamics_demo bench closed_loop_demo loop_threads

forward_dynamics_demo: forward_dynamics_demo.c $(BUILD)/include/contirobot.h
	$(CC) $(CFLAGS) -I$(BUILD)/include $< -o $@ -L$(BUILD)/lib -lcontirobot \
		-Wl,-rpath,$(abspath $(BUILD))/lib -lm $(LDFLAGS)

# The closed loop (needs a library built with a loop: the default of build.py).
closed_loop_demo: closed_loop_demo.c $(BUILD)/include/contirobot.h
	$(CC) $(CFLAGS) -I$(BUILD)/include $< -o $@ -L$(BUILD)/lib -lcontirobot \
		-Wl,-rpath,$(abspath $(BUILD))/lib -lm $(LDFLAGS)

# The loop step from several threads at once (pthreads).
loop_threads: loop_threads.c $(BUILD)/include/contirobot.h
	$(CC) $(CFLAGS) -pthread -I$(BUILD)/include $< -o $@ -L$(BUILD)/lib -lcontirobot \
		-Wl,-rpath,$(abspath $(BUILD))/lib -lm $(LDFLAGS)

clean:
	rm -f forward_dynamics_demo bench closed_loop_demo loop_threads

.PHONY: clean

# The timing harness loads any generated library at run time (no header needed).
bench: bench.c
	$(CC) $(CFLAGS) $< -o $@ -ldl $(LDFLAGS)
