# Build the embedded examples against an export (pfcdob export-c --out $(CTL)).
#   make CTL=ctl host      host demo, runs it: demo.csv (t,r,y,u,d_hat)
#   make CTL=ctl cortex-m  the bare Cortex-M4F skeleton for QEMU's mps2-an386: fw.elf
CTL     ?= ctl
CC      ?= cc
CFLAGS  ?= -std=c99 -Wall -Wextra -Werror -pedantic -O2 -ffp-contract=off
ARM_CC  ?= arm-none-eabi-gcc
M4FLAGS ?= -mcpu=cortex-m4 -mfpu=fpv4-sp-d16 -mfloat-abi=hard -mthumb
OUT     ?= build
HERE    := $(dir $(lastword $(MAKEFILE_LIST)))

.PHONY: host cortex-m clean

host: $(OUT)/demo
	$(OUT)/demo > $(OUT)/demo.csv
	@echo wrote $(OUT)/demo.csv

$(OUT)/demo: $(HERE)host/main.c $(CTL)/pfcdob_ctl.c $(CTL)/pfcdob_ctl.h
	mkdir -p $(OUT)
	$(CC) $(CFLAGS) -I$(CTL) $(HERE)host/main.c $(CTL)/pfcdob_ctl.c -lm -o $@

cortex-m: $(OUT)/fw.elf

$(OUT)/fw.elf: $(HERE)cortex_m/main.c $(HERE)cortex_m/startup.c $(CTL)/pfcdob_ctl.c
	mkdir -p $(OUT)
	$(ARM_CC) $(M4FLAGS) $(CFLAGS) -ffunction-sections -fdata-sections -I$(CTL) \
	    $(HERE)cortex_m/main.c $(HERE)cortex_m/startup.c $(CTL)/pfcdob_ctl.c \
	    -T $(HERE)cortex_m/mps2_an386.ld -nostartfiles --specs=nano.specs \
	    --specs=nosys.specs -Wl,--gc-sections -o $@
	arm-none-eabi-size $@

clean:
	rm -rf $(OUT)
